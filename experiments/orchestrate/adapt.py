"""`python -m slapjax adapt`: replay one take as a live demonstration to an online adapter.

    python -m slapjax adapt --workdir runs/synthetic --take synth_k10_0 \
        [--speed 1.0|max] [--out DIR] [--arg steps=25,...] [--set online.lr=3e-4] [--resume]

    summary = adapt("runs/synthetic", "synth_k10_0", speed=None)   # None: as fast as possible

The take (a name in the run's dataset, e.g. a demonstration of a kitchen held out of
training) streams from its raw recording (`data_pipeline.stream`) into a
`slapjax.online.Adapter` of the run (budgets: `experiments/online.py`). The take's unseen
tasks (the dataset's split, as in the report's fine-tuning section) are the test: their
segments are not sent. After every update, d_F is measured on (a) the take's unseen tasks
on all of its images and (b) the held-out images of the trained kitchens (every task);
meanwhile a thread keeps asking for predictions and times them. Writes DIR/adapt.json
(default DIR: RUN/adapt/TAKE), DIR/adapt.png (the curves), DIR/latency.png and the
adapter's state DIR/adapter.npz (`--resume` continues from it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

import numpy as np

ADAPT_JSON = "adapt.json"
CURVE_PLOT = "adapt.png"
LATENCY_PLOT = "latency.png"
STATE = "adapter.npz"
CURVE_PARTIAL = "curve.partial.json"  # the curve up to the last checkpoint, for --resume


def _eval_sets(data_dir, run_config, take: str, eval_images: int, seed: int):
    """{"unseen": ..., "trained": ...}: images, pair (row, slot) and task index per set."""
    from slapjax import input_pipeline
    from slapjax.selection import Selection

    meta = input_pipeline.example_metadata(data_dir)
    rows = np.flatnonzero(meta["take_name"] == take)
    if not len(rows):
        raise ValueError(f"{data_dir}: take {take!r} has no records in the run's dataset")
    kitchen = str(meta["kitchen"][rows[0]])
    selection = Selection.from_config(run_config)
    trained = selection.rows(meta["kitchen"], meta["take_name"]) & meta["heldout"]
    trained &= meta["kitchen"] != kitchen
    trained = np.flatnonzero(trained)
    if eval_images and len(trained) > eval_images:
        rng = np.random.default_rng([seed, 5])
        trained = np.sort(rng.choice(trained, eval_images, replace=False))
    sets = {}
    features = ("image", "target_mean", "target_sigma", "task_index", "task_mask", "task_seen")
    for name, idx in (("unseen", rows), ("trained", trained)):
        if not len(idx):
            continue  # no other kitchen trained on: no forgetting to measure
        a = input_pipeline.decode_examples(data_dir, idx, features=features)
        mask = a["task_mask"] & (~a["task_seen"] if name == "unseen" else True)
        ri, ti = np.nonzero(mask)
        sets[name] = {
            "images": a["image"],
            "ri": ri,
            "task": a["task_index"][ri, ti],
            "target_mean": a["target_mean"][ri, ti],
            "target_sigma": a["target_sigma"][ri, ti],
        }
    return kitchen, sets


def _score(adapter, sets, task_emb, params, cache) -> dict:
    """Mean d_F of each set with `params` (image embeddings reused while E_V is unchanged)."""
    from slapjax import regions

    out = {}
    for name, s in sets.items():
        key = (name, id(params["clip"]) if adapter.config.train_vision else 0)
        if key not in cache:
            cache[key] = adapter.embed_images(s["images"], params)
        e_v = cache[key][s["ri"]]
        mu, sigma = adapter.pairs(e_v, task_emb[s["task"]], params)
        d = regions.frechet_distance_np(mu, sigma, s["target_mean"], s["target_sigma"])
        out[name] = float(d.mean()) if len(d) else None
    return out


START_OVER = (
    "--resume cannot continue from it: run without --resume to stream the take from its start "
    "(that replaces the file)"
)


def _check_resumable(state_path: str) -> None:
    """ValueError, one line saying how to start over, unless `state_path` is a readable
    adapter checkpoint (whether it fits the run is known once the adapter is made)."""
    from slapjax.online import checkpoint

    if not os.path.exists(state_path):
        raise ValueError(
            f"--resume: no adapter checkpoint {state_path} to continue from; run without "
            "--resume to stream the take from its start"
        )
    try:
        checkpoint.read(state_path)
    except checkpoint.CheckpointError as e:
        raise ValueError(f"{e}; {START_OVER}") from None


def _percentiles(values, scale=1.0) -> dict:
    v = np.asarray(values, np.float64) * scale
    if not len(v):
        return {"p50": None, "p99": None, "max": None, "n": 0}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(v.max()), "n": int(len(v))}


def _finetune_head(workdir: str, take: str) -> float | None:
    """Table III's offline FT A for `take`, when the run's report.json has it."""
    import json

    path = os.path.join(workdir, "report.json")
    try:
        with open(path) as f:
            ft = json.load(f).get("finetune", {})
        return float(ft[take]["demo_unseen"]["head"]["mean"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def adapt(
    workdir: str,
    take: str,
    *,
    speed: float | None = None,
    out: str | None = None,
    arg: str | None = None,
    overrides=(),
    data_dir: str | None = None,
    root: str | None = None,
    resume: bool = False,
    checkpoint_every: float = 30.0,
    progress: bool = True,
) -> dict:
    """Streams `take` into an adapter of the run in `workdir`; returns what adapt.json holds.

    Every `checkpoint_every` seconds of stream time (0: only at the end) the adapter's
    state goes to DIR/adapter.npz and the curve so far to DIR/curve.partial.json, so
    that `resume=True` after a crash or a restart continues from there.
    """
    from data_pipeline.stream import take_stream
    from data_pipeline.take_to_scene import PrepareOptions
    from slapjax import config as config_lib
    from slapjax import files, input_pipeline
    from slapjax.lock import RunLock
    from slapjax.online import Adapter, AdapterConfig, TaskEvent, checkpoint
    from slapjax.run import Run

    t_start = time.time()
    if not checkpoint_every >= 0:
        raise ValueError(f"--checkpoint-every must be >= 0 seconds, got {checkpoint_every}")

    def say(msg):
        if progress:
            print(f"[adapt {time.time() - t_start:5.1f}s] {msg}", flush=True)

    exp = config_lib.load_experiment("online", arg, overrides)
    cfg = AdapterConfig.from_dict(exp.online)
    out = out or os.path.join(os.path.abspath(workdir), "adapt", take)
    state_path = os.path.join(out, STATE)
    if resume:  # before any work: a stream that cannot continue says so at once
        _check_resumable(state_path)
    run = Run.from_workdir(workdir)
    data_dir = data_dir or run.config.data.dir
    if root is None:
        root = run.config.data.get("egoexo_root", "") or ""
        if not root and "synthetic" in run.config:
            root = os.path.join(run.config.synthetic.root, "egoexo")
    if not root:
        raise ValueError("the take's raw recording: pass --root (the Ego-Exo4D download)")
    table = input_pipeline.load_task_table(data_dir)
    unseen_ids = {
        t["task_id"] for t in table["tasks"] if t["take_name"] == take and not t.get("seen", True)
    }
    kitchen, sets = _eval_sets(data_dir, run.config, take, int(exp.eval_images), cfg.seed)
    say(f"{take} ({kitchen}): {len(unseen_ids)} unseen tasks held back as the test")

    adapter = Adapter(run, cfg, data_dir=data_dir)
    task_emb = adapter.text_embeddings([t["description"] for t in table["tasks"]])
    cache: dict = {}
    curve: list[dict] = []
    lock = threading.Lock()
    t_stream = [time.perf_counter()]

    def record(published, info):
        scores = _score(adapter, sets, task_emb, published.params, cache)
        with lock:
            curve.append(
                {
                    "version": published.version,
                    "stream_time": published.stream_time,
                    "tasks_seen": published.tasks_seen,
                    "unseen_dF": scores.get("unseen"),
                    "trained_kitchens_dF": scores.get("trained"),
                    "update_seconds": info.get("seconds"),
                    "loss": info.get("loss"),
                    "wall_s": time.perf_counter() - t_stream[0],
                }
            )

    # One writer per output folder: a second `adapt` on it would interleave checkpoints.
    with RunLock(out, "slapjax adapt"):
        base = _score(adapter, sets, task_emb, run.params, cache)
        curve_path = os.path.join(out, CURVE_PARTIAL)
        skip = 0
        if resume:
            try:
                meta = checkpoint.restore(adapter, state_path)
            except checkpoint.CheckpointError as e:  # of another run or config
                raise ValueError(f"{e}; {START_OVER}") from None
            skip = adapter.observed
            say(f"resumed from {state_path}: {skip} observations, {meta['version']} updates")
            if os.path.exists(curve_path):
                with open(curve_path) as f:
                    version = adapter.published.version
                    curve.extend(c for c in json.load(f) if c["version"] < version)
        os.makedirs(out, exist_ok=True)

        def save_state():
            with files.writing(state_path, "saving the adapter's state"):
                checkpoint.save(adapter, state_path)  # waits for the queued updates first
            with lock, files.writing(curve_path, "saving the curve so far"):
                files.atomic_write_json(curve_path, sorted(curve, key=lambda c: c["version"]))

        p = adapter.published
        record(p, {"seconds": None, "loss": None})

        # Predictions all through the stream, timed; the thread runs until the last update.
        latencies: list[tuple[float, bool]] = []
        stop = threading.Event()
        probe = next(iter(sets.values()))["images"][:1]
        texts = [t["description"] for t in table["tasks"] if t["take_name"] == take]

        def ask():
            while not stop.is_set():
                busy = adapter.updating
                t0 = time.perf_counter()
                adapter.predict(probe, texts)
                latencies.append(((time.perf_counter() - t0) * 1e3, busy and adapter.updating))
                time.sleep(0.005)

        adapter.on_update = record
        adapter.predict(probe, texts)  # compiled before the timing starts
        asker = threading.Thread(target=ask, name="adapt-predict", daemon=True)
        options = PrepareOptions(
            velocity_threshold=cfg.velocity_threshold,
            min_still_frames=cfg.min_still_frames,
            sample_fps=cfg.sample_fps,
            frame_stride=cfg.frame_stride or None,
        )
        size = int(table.get("image_size", run.image_size))
        say(f"streaming {take} from {root} at {'max speed' if not speed else f'{speed}x'}")
        t_stream[0] = time.perf_counter()
        asker.start()
        try:
            n = 0
            next_save = checkpoint_every if checkpoint_every > 0 else float("inf")
            for obs in take_stream(root, take, size, options, pace=speed):
                if isinstance(obs, TaskEvent) and obs.task_id in unseen_ids:
                    continue  # the test tasks are never shown
                n += 1
                if n <= skip:
                    continue
                adapter.observe(obs)
                t = getattr(obs, "time_s", None)
                if t is not None and t >= next_save:
                    save_state()
                    next_save = (t // checkpoint_every + 1) * checkpoint_every
            adapter.wait()
        finally:
            stop.set()
            asker.join()
            adapter.close()
        stream_seconds = time.perf_counter() - t_stream[0]
        save_state()

        curve.sort(key=lambda c: c["version"])
        last = curve[-1]
        during = [ms for ms, busy in latencies if busy]
        summary = {
            "run": run.workdir,
            "take": take,
            "kitchen": kitchen,
            "speed": speed or "max",
            "unseen_tasks": sorted(unseen_ids),
            "tasks_fitted": [
                {"task_id": t.task_id, "text": t.text, **t.region.to_json()}
                for t in adapter.fitted()
            ],
            "config": dict(exp.online),
            "final": {
                "unseen_dF": last["unseen_dF"],
                "base_unseen_dF": base.get("unseen"),
                "finetune_head_dF": _finetune_head(run.workdir, take),
                "trained_kitchens_dF_before": base.get("trained"),
                "trained_kitchens_dF_after": last["trained_kitchens_dF"],
                "updates": last["version"],
            },
            "update_seconds": _percentiles(adapter.update_seconds),
            "predict_ms": _percentiles(during),
            "predict_ms_all": _percentiles([ms for ms, _ in latencies]),
            "curve": curve,
            "stream_seconds": round(stream_seconds, 2),
            "seconds": round(time.time() - t_start, 1),
            "plots": {"curve": CURVE_PLOT, "latency": LATENCY_PLOT},
        }
        os.makedirs(out, exist_ok=True)
        draw_curve(summary, os.path.join(out, CURVE_PLOT))
        draw_latency(summary, adapter.update_seconds, latencies, os.path.join(out, LATENCY_PLOT))
        with files.writing(os.path.join(out, ADAPT_JSON), "writing the summary"):
            files.atomic_write_json(os.path.join(out, ADAPT_JSON), summary)
    f = summary["final"]
    say(
        f"unseen d_F {_m(f['base_unseen_dF'])} -> {_m(f['unseen_dF'])} m (offline FT A: "
        f"{_m(f['finetune_head_dF'])}); trained kitchens {_m(f['trained_kitchens_dF_before'])}"
        f" -> {_m(f['trained_kitchens_dF_after'])} m; update p99 "
        f"{_m(summary['update_seconds']['p99'])} s, predict p99 during updates "
        f"{_m(summary['predict_ms']['p99'], 1)} ms -> {os.path.join(out, ADAPT_JSON)}"
    )
    return summary


def _m(value, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def draw_curve(summary: dict, path: str) -> None:
    """d_F against stream time and against tasks seen, with the base and offline levels."""
    from slapjax.evaluators import common

    plt = common.pyplot()
    curve, final = summary["curve"], summary["final"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, key, label in (
        (axes[0], "stream_time", "stream time (s)"),
        (axes[1], "tasks_seen", "tasks seen"),
    ):
        x = [c[key] for c in curve]
        ax.plot(x, _nan([c["unseen_dF"] for c in curve]), "o-", label="online: unseen tasks")
        ax.plot(
            x,
            _nan([c["trained_kitchens_dF"] for c in curve]),
            "s-",
            label="online: trained kitchens",
        )
        if final.get("base_unseen_dF") is not None:
            ax.axhline(final["base_unseen_dF"], color="grey", ls=":", label="base (unseen tasks)")
        if final.get("finetune_head_dF") is not None:
            ax.axhline(final["finetune_head_dF"], color="k", ls="--", label="offline FT A")
        ax.set_xlabel(label)
    axes[0].set_ylabel("d_F (m)")
    axes[1].legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"Online adaptation on {summary['take']} ({summary['kitchen']})")
    common.save_figure(fig, path)


def _nan(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], np.float64)


def draw_latency(summary: dict, update_seconds, latencies, path: str) -> None:
    from slapjax.evaluators import common

    plt = common.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    axes[0].hist(update_seconds, bins=20, color="C0")
    axes[0].axvline(1.0, color="r", ls="--", label="budget 1 s")
    axes[0].set_xlabel("update (s)")
    axes[0].set_ylabel("updates")
    axes[0].legend(frameon=False, fontsize=8)
    during = [ms for ms, busy in latencies if busy]
    idle = [ms for ms, busy in latencies if not busy]
    bins = np.linspace(0, max([1.0] + [ms for ms, _ in latencies]), 30)
    axes[1].hist([idle, during], bins=bins, stacked=True, label=["idle", "during an update"])
    axes[1].axvline(100.0, color="r", ls="--", label="p99 budget 100 ms")
    axes[1].set_xlabel("predict (ms)")
    axes[1].set_ylabel("calls")
    axes[1].legend(frameon=False, fontsize=8)
    fig.suptitle(f"Latencies, {summary['take']} at {summary['speed']} speed")
    common.save_figure(fig, path)


def _speed(text: str) -> float | None:
    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed: a number > 0 or 'max', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"--speed: a number > 0 or 'max', got {text!r}")
    return value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax adapt",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--workdir", required=True, help="the trained run folder")
    parser.add_argument("--take", required=True, help="a take name of the run's dataset")
    parser.add_argument("--speed", type=_speed, default=1.0, help="1.0: real time (default); max")
    parser.add_argument("--out", default=None, help="output folder (RUN/adapt/TAKE)")
    parser.add_argument("--arg", default=None, help="experiments/online.py switches")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--data", default=None, help="the TFDS dir (default: the run's)")
    parser.add_argument("--root", default=None, help="the raw takes (default: the run's)")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/adapter.npz")
    parser.add_argument(
        "--checkpoint-every",
        type=float,
        default=30.0,
        metavar="S",
        help="save the adapter's state every S seconds of stream time (default %(default)s; "
        "0: only at the end)",
    )
    args = parser.parse_args(argv)
    from data_pipeline import egoexo
    from slapjax.config import ConfigError
    from slapjax.files import StorageError
    from slapjax.lock import LockError
    from slapjax.run import RunError

    try:
        adapt(
            args.workdir,
            args.take,
            speed=args.speed,
            out=args.out,
            arg=args.arg,
            overrides=args.set,
            data_dir=args.data,
            root=args.root,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
        )
    except (ConfigError, RunError, ValueError, FileNotFoundError, egoexo.EgoExoError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except LockError as e:  # another adapt writes into --out
        print(f"error: {e}", file=sys.stderr)
        return 2
    except StorageError as e:  # the disk filled up (or went read-only) under --out
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
