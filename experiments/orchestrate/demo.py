"""`make demo`: the whole method on the synthetic kitchens, from a fresh clone.

    make demo
    python -m slapjax demo [--runs runs] [--set train.epochs=5] [--ft-epochs 25]

Steps, each skipped when its output already exists (so a second `make demo`,
or one after an interruption, picks up where the first stopped; an
interrupted training resumes from its last checkpoint):

  1. data     synthetic kitchens generated, prepared and built (data/synthetic/),
              and the small CLIP pretrained on them (runs/clip_synthetic/clip):
              `experiments.synthetic.prepare`
  2. train    `synthetic` -> RUNS/synthetic
  3. train    `ev_frozen` on top of it (the E_V-frozen ablation) -> RUNS/synthetic_ev_frozen
  4. tune     per-scene fine-tuning on one demonstration (one take) of a kitchen
              held out of training (`data.exclude_kitchens`), head only and all,
              once per take of those kitchens (--ft-takes limits how many)
              -> RUNS/synthetic_ft/<take>/{head,all}
  5. adapt    online adaptation (`python -m slapjax adapt`, experiment `online`): each
              demonstration of step 4 streamed into the trained run as fast as possible
              -> RUNS/synthetic/adapt/<take>/adapt.json and plots
  6. train    `synthetic_modes` (the same recipe with model.modes = 3: a mixture of
              task regions, trained with the mixture Wasserstein distance)
              -> RUNS/synthetic_modes
  7. eval     `slapjax.evaluate` -> RUNS/synthetic/report.md, report.json, plots
              (its `modes` section compares RUNS/synthetic_modes with RUNS/synthetic)

A run counts as done when its folder holds `result.json` (its final metrics,
written here once `train_and_evaluate` returns); the evaluation is redone
only when a run is newer than the report. Budget: about 30 minutes on 2 CPU
cores; the time of every step is printed and saved to RUNS/synthetic/demo.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from slapjax import files

RESULT = "result.json"


class Steps:
    """Prints a banner per step with the elapsed time, and keeps the timings."""

    def __init__(self):
        self.t0 = time.time()
        self.times: dict[str, float] = {}

    def run(self, name: str, done: bool, fn):
        elapsed = time.time() - self.t0
        if done:
            print(f"\n=== [{elapsed / 60:5.1f} min] {name}: already done, skipped", flush=True)
            self.times[name] = 0.0
            return None
        print(f"\n=== [{elapsed / 60:5.1f} min] {name}", flush=True)
        start = time.time()
        out = fn()
        self.times[name] = round(time.time() - start, 1)
        print(f"=== {name}: {self.times[name] / 60:.1f} min", flush=True)
        return out


def train_run(config, workdir: str) -> dict:
    """Trains (or resumes) `config` in `workdir` and marks it done with result.json."""
    from slapjax import train

    start = time.time()
    metrics = train.train_and_evaluate(config, workdir)
    metrics["seconds"] = round(time.time() - start, 1)
    files.atomic_write_json(os.path.join(workdir, RESULT), metrics)
    return metrics


def is_done(workdir: str) -> bool:
    return os.path.exists(os.path.join(workdir, RESULT))


def demo_takes(tfds_dir: str, kitchens: list[str], per_kitchen: int = 0) -> list[str]:
    """The demonstrations: the first `per_kitchen` takes (0: all) of each kitchen, by name.

    Each take is a separate single-demonstration study; several per kitchen
    give Table III more unseen tasks than one take's 20% split holds.
    """
    from slapjax import input_pipeline, selection

    table = input_pipeline.load_task_table(tfds_dir)
    try:
        return selection.takes_of_kitchens(table, kitchens, per_kitchen)
    except ValueError as e:
        raise ValueError(f"held-out {e} ({tfds_dir}/tasks.json)") from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--runs", default="runs", help="folder of the run folders")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a field of the synthetic and ev_frozen configs (repeatable)",
    )
    parser.add_argument("--ft-epochs", type=int, default=25, help="fine-tuning epochs")
    parser.add_argument(
        "--ft-takes",
        type=int,
        default=0,
        help="demonstrations per held-out kitchen, each fine-tuned separately (0: every take)",
    )
    args = parser.parse_args(argv)

    from experiments import synthetic
    from experiments.orchestrate import adapt
    from slapjax import config as config_lib
    from slapjax import evaluate, selection, train

    steps = Steps()
    base_dir = os.path.join(args.runs, "synthetic")
    frozen_dir = os.path.join(args.runs, "synthetic_ev_frozen")
    modes_dir = os.path.join(args.runs, "synthetic_modes")
    ft_root = os.path.join(args.runs, "synthetic_ft")
    try:
        config = config_lib.load_experiment("synthetic", None, args.set)
        steps.run("1. synthetic kitchens and their CLIP", False, lambda: synthetic.prepare(config))
        steps.run(
            f"2. train SLAP ({base_dir})", is_done(base_dir), lambda: train_run(config, base_dir)
        )
        frozen = config_lib.load_experiment("ev_frozen", "parent=synthetic", args.set)
        steps.run(
            f"3. train SLAP with E_V frozen ({frozen_dir})",
            is_done(frozen_dir),
            lambda: train_run(frozen, frozen_dir),
        )
        held_out = selection.Selection.from_config(config).exclude_kitchens
        takes = demo_takes(config.data.dir, list(held_out), args.ft_takes)
        for take in takes:
            for kind in ("head", "all"):
                workdir = os.path.join(ft_root, take, kind)
                ft = config_lib.load_experiment(
                    f"finetune_{kind}",
                    f"parent=synthetic,from={base_dir},take={take},epochs={args.ft_epochs}",
                )
                steps.run(
                    f"4. fine-tune {'the head' if kind == 'head' else 'E_V and the head'} "
                    f"on one demonstration ({take}) -> {workdir}",
                    is_done(workdir),
                    lambda ft=ft, workdir=workdir: train_run(ft, workdir),
                )
        online_jsons = []
        for take in takes:
            online_json = os.path.join(base_dir, "adapt", take, "adapt.json")
            online_jsons.append(online_json)
            steps.run(
                f"5. adapt online to one demonstration streamed in ({take}) "
                f"-> {os.path.dirname(online_json)}",
                os.path.exists(online_json),
                lambda take=take: adapt.adapt(base_dir, take, speed=None),
            )
        modes = config_lib.load_experiment("synthetic_modes", None, args.set)
        steps.run(
            f"6. train SLAP with a mixture of {modes.model.modes} regions per task ({modes_dir})",
            is_done(modes_dir),
            lambda: train_run(modes, modes_dir),
        )
        report_path = os.path.join(base_dir, "report.json")
        inputs = [os.path.join(d, RESULT) for d in (base_dir, frozen_dir, modes_dir)]
        inputs += online_jsons
        for dirpath, _, names in os.walk(ft_root):
            inputs += [os.path.join(dirpath, f) for f in names if f == RESULT]
        fresh = os.path.exists(report_path) and all(
            os.path.getmtime(p) < os.path.getmtime(report_path) for p in inputs
        )
        report = steps.run(
            "7. evaluation",
            fresh,
            lambda: evaluate.evaluate(
                base_dir, frozen=frozen_dir, finetune=ft_root, modes=modes_dir
            ),
        )
    except (config_lib.ConfigError, train.TrainingError, evaluate.EvalError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if report is None:
        with open(report_path) as f:
            report = json.load(f)
    total = round(time.time() - steps.t0, 1)
    files.atomic_write_json(
        os.path.join(base_dir, "demo.json"), {"step_seconds": steps.times, "total_seconds": total}
    )
    print(f"\n{headline(report)}")
    print(f"\ndemo finished in {total / 60:.1f} min; report: {os.path.join(base_dir, 'report.md')}")
    return 0


def headline(r: dict) -> str:
    """A few lines with the report's main numbers."""
    lines = ["Headline numbers (see report.md for tables, tests and plots):"]
    cell = r["localization"]["cells"]["unseen_image_unseen_task"]
    for key, label in (
        ("slap", "SLAP"),
        ("slap_ev_frozen", "SLAP (E_V frozen)"),
        ("clip_nn", "CLIP-NN"),
    ):
        if key in cell and cell[key]["n"]:
            lines.append(
                f"  d_F unseen image x unseen task, {label}: "
                f"{cell[key]['mean']:.2f} ± {cell[key]['std']:.2f} m"
            )
    test = r["localization"]["tests"].get("clip_nn_vs_slap")
    if test and test.get("t") is not None:
        lines.append(
            f"  paired t-test CLIP-NN vs SLAP: t({test['dof']}) = {test['t']:.2f}, "
            f"p = {test['p']:.3g}"
        )
    g = r["grounding"]
    acc = ", ".join(
        f"{k} {m['accuracy'] * 100:.0f}%" for k, m in g["methods"].items() if m.get("n")
    )
    lines.append(f"  grounding (chance {g['chance'] * 100:.0f}%): {acc}")
    labels = {"clip_nn": "CLIP-NN", "base": "base", "head": "FT head", "all": "FT all"}
    for take, ft in r.get("finetune", {}).items():
        per = ft["demo_unseen"]
        vals = ", ".join(
            f"{label} {per[k]['mean']:.2f}"
            for k, label in labels.items()
            if per.get(k, {}).get("n")
        )
        where = "all demos" if take == "pooled" else f"{ft['kitchen']} (demo {take})"
        lines.append(f"  fine-tuning, {where}, d_F on the demo's unseen tasks: {vals}")
    m = r.get("online_summary") or {}
    if m.get("unseen_dF") is not None:
        lines.append(
            f"  online adaptation, mean over {m['takes']} streamed demos: d_F on the unseen tasks "
            f"{m['unseen_dF']:.2f} (offline FT head {m['finetune_head_dF'] or float('nan'):.2f}), "
            f"trained kitchens {m['trained_kitchens_dF_before']:.3f} -> "
            f"{m['trained_kitchens_dF_after']:.3f}"
        )
    if "modes" in r:
        from slapjax.evaluators import modes

        lines.append(f"  {modes.headline(r['modes'])}")
    return "\n".join(lines)
