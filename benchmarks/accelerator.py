"""The base recipe's train step on this machine's accelerator, and what 150 epochs would take.

    .venv/bin/python -m benchmarks.accelerator [--small] [--batch 256] [--out runs/benchmarks]

For ViT-B/32 (and ViT-L/14 on a card with the memory for it) in bfloat16 and float32, with the
step built as the trainer builds it (`benchmarks/train_step.py`'s `StepFn`: state replicated and
donated, batch sharded over `Mesh(('data',))`): the compile time, images/s of the step on a
batch already on the device, its FLOP/s (XLA's cost analysis) against the device's peak, and
the step fed by each `data.cache` mode (`device`, `host`, and `none`, the grain loader with no
workers) over a generated dataset of noisy JPEGs at the recipe's size, each against the step on
the pre-made batch (timed round-robin, each step waited for). The peaks are published dense
figures keyed by `jax.devices()[0].device_kind` (`PEAKS`); a float32 step is compared with
what JAX's default precision runs float32 dots at (TF32 tensor cores on Ampere and later GPUs,
one bfloat16 pass on TPUs). On a CPU the peak is `benchmarks/matmul_peak.py`'s, measured here.

The projected wall time of 150 epochs over 8,000 images (the paper's Ego-Exo4D subset) and
over 100,000 comes twice: from the measured images/s, and from the step's FLOPs at 40% of each
listed card's peak. `--small`: batch 4 and 2 timed rounds, for a CPU (under 3 minutes).
Writes accelerator.json and accelerator.md under `--out`.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

import jax
import numpy as np

from benchmarks import common, matmul_peak
from benchmarks import input_pipeline as bench_ip
from benchmarks import train_step as ts
from slapjax import clip as clip_lib
from slapjax import data_cache, model
from slapjax import input_pipeline as ip

EPOCHS = 150
IMAGES = (8_000, 100_000)  # the paper's subset at 2 frames/s; a larger Ego-Exo4D selection
UTILISATION = 0.4  # of the peak, for the FLOP-based projection
MODE_NAMES = {"device": "device", "host": "host", "none": "none (grain, no workers)"}
# Cards the markdown lists projections for (the JSON has every card of PEAKS).
SHOWN = ("H100 SXM", "A100", "V100 (no bf16 tensor cores)", "L4", "TPU v5e", "TPU v5p")
T = 1e12
# (substring of device_kind, card, dense bf16 FLOP/s, FLOP/s of JAX's default float32 dot).
# NVIDIA data sheets (dense, no sparsity; float32 at TF32 where the card has it) and Google
# Cloud's TPU pages (float32 at default precision is one bf16 pass). First match wins.
PEAKS = (
    ("H100 PCIe", "H100 PCIe", 756 * T, 378 * T),
    ("H100", "H100 SXM", 989 * T, 495 * T),
    ("H200", "H200", 989 * T, 495 * T),
    ("A100", "A100", 312 * T, 156 * T),
    ("V100", "V100 (no bf16 tensor cores)", 15.7 * T, 15.7 * T),
    ("L4", "L4", 121 * T, 60 * T),
    ("A10G", "A10G", 70 * T, 35 * T),
    ("RTX 4090", "RTX 4090", 165 * T, 82.6 * T),
    ("TPU v4", "TPU v4", 275 * T, 275 * T),
    ("TPU v5 lite", "TPU v5e", 197 * T, 197 * T),
    ("TPU v5e", "TPU v5e", 197 * T, 197 * T),
    ("TPU v5", "TPU v5p", 459 * T, 459 * T),
    ("TPU v6", "TPU v6e", 918 * T, 918 * T),
)


def device_peak(kind: str) -> dict | None:
    """{"card", "bfloat16", "float32"} for a device_kind string, or None when not listed."""
    for pattern, card, bf16, fp32 in PEAKS:
        if pattern.lower() in kind.lower():
            return {"card": card, "bfloat16": bf16, "float32": fp32, "source": "published"}
    return None


def measured_peak() -> dict:
    r = matmul_peak.run(n=1024, repeats=3)
    return {
        "card": "this CPU",
        "bfloat16": r["jax_bfloat16"],
        "float32": r["jax_float32"],
        "source": "measured (benchmarks.matmul_peak, 1024^3)",
    }


# =============================================================================
# Measuring
# =============================================================================


def make_setup(preset: str, dtype: str) -> ts.Setup:
    """`train_step.make_setup("vit_b32")` with another CLIP preset (vit_l14) allowed."""
    config = ts.recipe_config("vit_b32", (f"clip.preset={preset}", f"model.dtype={dtype}"))
    clip_config = clip_lib.preset(preset).replace(dtype=model.compute_dtype(config))
    rng = jax.random.key(0)
    clip_params = jax.tree.map(
        np.asarray, jax.jit(lambda r: clip_lib.init_params(clip_config, r))(rng)
    )
    head = model.head_from_config(config)
    dummy = np.zeros((1, clip_config.projection_dim), np.float32)
    head_params = jax.jit(head.init)(jax.random.fold_in(rng, 2), dummy, dummy[:, None])["params"]
    params = {"clip": clip_params, "head": jax.tree.map(np.asarray, head_params)}
    text = ts.random_text_tables(clip_config.projection_dim)
    slots = ts.TASK_SLOTS["vit_b32"]
    return ts.Setup(f"{preset}", config, clip_config, f"preset {preset}", head, params, text, slots)


def feeders(step: ts.StepFn, data_dir, batch: int) -> tuple[dict, dict, dict]:
    """({mode: a zero-argument callable running one fed step}, decode figures, one batch of
    the dataset already on the device)."""
    run = step.run_compiled
    info = {}
    with common.timer() as decode:
        dev = data_cache.make_cached_loader(
            data_dir, mode="device", batch_size=batch, seed=0, budget_gb=8.0, heldout=None,
            mesh=step.mesh,
        )  # fmt: skip
    info["decode_s"] = decode.s
    info["examples"] = dev.order.n
    host = data_cache.make_cached_loader(
        data_dir, mode="host", batch_size=batch, seed=0, budget_gb=8.0, heldout=None
    )
    grain = iter(ip.make_train_loader(data_dir, batch_size=batch, seed=0, heldout=None))
    # The pre-made batch is one of the dataset's own: a batch made up here lacked the mixture
    # targets (`target_modes`, `target_mode_mask`) that every dataset now carries and the
    # trainer feeds, so each fed step had another input tree and traced the step again.
    premade = step.shard(data_cache.step_batch(next(host)))

    def batches(it, on_device):
        if on_device:
            return lambda: data_cache.step_batch(next(it))
        return lambda: step.shard(data_cache.step_batch(next(it)))

    make = {"device": batches(dev, True), "host": batches(host, False)}
    make["none"] = batches(grain, False)
    for mode, fn in make.items():
        same_inputs(premade, fn(), mode)
        # A batch alone, ready on the device: what each mode adds to a step that waits for it.
        info[f"batch_s_{mode}"] = common.fastest_time(lambda fn=fn: jax.block_until_ready(fn()), 5)
    fed = {mode: lambda fn=fn: jax.block_until_ready(run(fn())) for mode, fn in make.items()}
    return fed, info, premade


def signature(batch: dict) -> dict:
    """{key: (shape, dtype, weak type)}: what decides whether a jitted step traces again."""
    return {
        k: (tuple(v.shape), str(v.dtype), bool(getattr(v, "weak_type", False)))
        for k, v in batch.items()
    }


def same_inputs(premade: dict, fed: dict, mode: str) -> None:
    """Raises, naming the difference, when a fed batch would not reuse the pre-made batch's
    compiled step."""
    a, b = signature(premade), signature(fed)
    if a != b:
        diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        raise ValueError(
            f"data.cache={mode}: the fed batch differs from the pre-made one in "
            + ", ".join(f"{k} ({a.get(k, 'absent')} vs {b.get(k, 'absent')})" for k in diff)
        )


def measure(preset: str, dtype: str, batch: int, repeats: int, data_dir=None) -> dict:
    setup = make_setup(preset, dtype)
    step = ts.StepFn(setup)
    out = {"preset": preset, "dtype": dtype, "batch": batch}
    if data_dir is not None:
        feed, info, premade = feeders(step, data_dir, batch)
        out.update(info)
    else:
        feed, premade = {}, step.shard(ts.make_batches(setup, batch)[0])
    with common.timer() as compile_time:
        compiled = step.compile(premade)
    out["compile_s"] = compile_time.s
    out["flops"] = ts.compiled_flops(compiled)
    # One warm-up round: the pre-made step runs once, the gathers compile, grain starts.
    fns = {"premade": lambda: jax.block_until_ready(step.run_compiled(premade)), **feed}
    times = common.fastest(fns, repeats, warmup=1)
    out["step_s"] = times.pop("premade")
    out["feed_s"] = times
    assert step.traces == 1, f"the step was traced {step.traces} times"
    return out


def dataset(root: pathlib.Path, batch: int, image_size: int) -> pathlib.Path:
    """Noisy JPEG scenes at `image_size`, three batches' worth, with T task slots."""
    frames = max(8, -(-3 * batch // 2))
    return ip.dataset_dir(
        bench_ip.generate(
            root, takes=2, frames=frames, tasks=ts.TASK_SLOTS["vit_b32"], image_size=image_size
        )
    )


# =============================================================================
# The report
# =============================================================================


def hms(seconds: float) -> str:
    seconds = float(seconds)
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def build_report(m: dict) -> dict:
    """Derived figures from a measurement {device_kind, peak, runs: [measure()...]}."""
    peak, rows = m["peak"], []
    for r in m["runs"]:
        ips = r["batch"] / r["step_s"]
        flop_s = r["flops"] / r["step_s"]
        per_image = r["flops"] / r["batch"]
        row = {
            **r,
            "images_per_s": ips,
            "flop_per_s": flop_s,
            "peak_flop_per_s": peak[r["dtype"]],
            "of_peak": flop_s / peak[r["dtype"]],
            "flops_per_image": per_image,
            "feed_ratio": {k: r["step_s"] / v for k, v in r.get("feed_s", {}).items()},
            "projected_measured_s": {n: EPOCHS * n / ips for n in IMAGES},
            "projected_at_40pct_s": {
                card: {n: EPOCHS * n * per_image / (UTILISATION * p) for n in IMAGES}
                for card, p in _cards(r["dtype"], peak)
            },
        }
        rows.append(row)
    return {**{k: v for k, v in m.items() if k != "runs"}, "epochs": EPOCHS, "runs": rows}


def _cards(dtype: str, peak: dict) -> list[tuple[str, float]]:
    cards = {card: (bf16 if dtype == "bfloat16" else fp32) for _, card, bf16, fp32 in PEAKS}
    return [(peak["card"], peak[dtype]), *((c, p) for c, p in cards.items() if c != peak["card"])]


def markdown(rep: dict) -> str:
    n_small, n_big = IMAGES
    peak = rep["peak"]
    lines = [
        f"Device: {rep['device_kind']} ({rep['platform']}); peak {peak['source']}: "
        f"bf16 {peak['bfloat16'] / T:.3g} TFLOP/s, float32 {peak['float32'] / T:.3g} TFLOP/s.",
        "",
        "| model | dtype | batch | compile | step | images/s | TFLOP/s | of peak | "
        f"projected {EPOCHS} epochs x {n_small:,} | projected x {n_big:,} |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rep["runs"]:
        meas = r["projected_measured_s"]
        lines.append(
            f"| {r['preset']} | {r['dtype']} | {r['batch']} | {r['compile_s']:.1f} s | "
            f"{r['step_s'] * 1e3:.0f} ms | {r['images_per_s']:.1f} | "
            f"{r['flop_per_s'] / T:.3g} | {100 * r['of_peak']:.0f}% | "
            f"{hms(meas[n_small])} | {hms(meas[n_big])} |"
        )
    lines += ["", "Feeding the step (speed against the step on a batch already on the device):", ""]
    lines += [
        "| model | dtype | examples | decode once | mode | fed step / pre-made | batch alone |"
    ]
    lines += ["|---|---|---|---|---|---|---|"]
    for r in rep["runs"]:
        for mode, ratio in r["feed_ratio"].items():
            lines.append(
                f"| {r['preset']} | {r['dtype']} | {r['examples']} | "
                f"{r['examples'] / r['decode_s']:.0f} examples/s | {MODE_NAMES[mode]} | "
                f"{ratio:.3f} | {r[f'batch_s_{mode}'] * 1e3:.2f} ms |"
            )
    lines += [
        "",
        f"Projected {EPOCHS} epochs at {UTILISATION:.0%} of each card's peak, from the step's "
        "FLOPs per image measured here:",
        "",
        f"| projected on | model | dtype | x {n_small:,} images | x {n_big:,} images |",
        "|---|---|---|---|---|",
    ]
    for r in rep["runs"]:
        for card, t in r["projected_at_40pct_s"].items():
            if card in SHOWN or card == peak["card"]:
                lines.append(
                    f"| projected {EPOCHS} epochs on {card} | {r['preset']} | {r['dtype']} | "
                    f"{hms(t[n_small])} | {hms(t[n_big])} |"
                )
    return "\n".join(lines) + "\n"


# =============================================================================
# Command line
# =============================================================================


def run(
    *,
    small: bool = False,
    batch: int | None = None,
    repeats: int | None = None,
    presets: tuple[str, ...] | None = None,
    dtypes: tuple[str, ...] | None = None,
) -> dict:
    """The report (`build_report`) of every preset and dtype; the first preset's first dtype
    is also fed by each `data.cache` mode. Defaults: ViT-B/32 (and ViT-L/14 on a card with
    40 GB), both dtypes, float32 first on a CPU (its bf16 dots are slow emulations)."""
    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    batch = batch or (4 if small else 8 if on_cpu else 256)
    batch = max(jax.device_count(), batch - batch % jax.device_count())
    repeats = repeats or (2 if small else 5)
    peak = measured_peak() if on_cpu else device_peak(dev.device_kind)
    if peak is None:
        print(f"{dev.device_kind}: no published peak listed; using the measured matmul peak")
        peak = measured_peak()
    runs = []
    dtypes = dtypes or (("float32", "bfloat16") if on_cpu else ("bfloat16", "float32"))
    if presets is None:
        memory = (dev.memory_stats() or {}).get("bytes_limit", 0) if not on_cpu else 0
        presets = ("vit_b32", "vit_l14") if memory >= 40e9 else ("vit_b32",)
    with tempfile.TemporaryDirectory() as tmp:
        size = clip_lib.preset(presets[0]).vision.image_size
        data_dir = dataset(pathlib.Path(tmp), batch, size)
        for j, preset in enumerate(presets):
            for i, dtype in enumerate(dtypes):
                b = batch if j == 0 else max(jax.device_count(), batch // 4)
                feed = data_dir if (i == 0 and j == 0) else None
                with common.timer() as took:
                    try:
                        runs.append(measure(preset, dtype, b, repeats, feed))
                    except Exception as e:  # ViT-L/14 out of memory: report what was measured
                        if j == 0:
                            raise
                        print(f"{preset} {dtype}: skipped ({str(e).splitlines()[0][:200]})")
                print(f"{preset} {dtype}: {took.s:.0f} s", file=sys.stderr)
    m = {"device_kind": dev.device_kind, "platform": dev.platform, "peak": peak, "runs": runs}
    return build_report(m)


def figures(rep: dict) -> dict:
    """The figures `benchmarks.run_all` spreads over processes."""
    out = {}
    for r in rep["runs"]:
        name = f"{r['preset']} {r['dtype']}"
        out[f"{name} step s"] = r["step_s"]
        out.update({f"{name} fed {k} / pre-made": v for k, v in r["feed_ratio"].items()})
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="batch 4, 2 rounds: a CPU run")
    parser.add_argument("--batch", type=int, default=None, help="images per step")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds")
    parser.add_argument("--preset", nargs="+", default=None, help="CLIP presets (the first fed)")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    presets = tuple(args.preset) if args.preset else None
    rep = run(small=args.small, batch=args.batch, repeats=args.repeats, presets=presets)
    text = markdown(rep)
    print(text)
    return common.finish(args, "accelerator", rep, text)


if __name__ == "__main__":
    main()
