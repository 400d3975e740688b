"""Sweeps: run a list of overrides of one experiment, then compare them in a table.

    make sweep SWEEP=smoke_lr
    python -m slapjax sweep --sweep smoke_lr [--shard 2/4] [--table-only]

A sweep file `experiments/sweeps/<name>.py` defines

    EXPERIMENT = "synthetic"          # the experiment every run starts from
    ARG = None                        # its switches (optional)
    RUNS = [                          # one dict per run
        {"name": "lr_1e-4", "set": ["optim.lr=1e-4"]},
        ...
    ]

Run i goes to `runs/sweeps/<name>/<run name>/` and writes `result.json`
(its final metrics). `--shard i/n` runs every n-th run starting at i (1-based),
so a scheduler can spread one sweep over n machines sharing the runs folder;
each shard rewrites `summary.md`/`summary.json` from every finished run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys

from slapjax import cli, files
from slapjax import config as config_lib


def sweep_names() -> list[str]:
    import experiments.sweeps as sweeps

    return sorted(
        m.name for m in pkgutil.iter_modules(sweeps.__path__) if not m.name.startswith("_")
    )


def load_sweep(name: str):
    names = sweep_names()
    if name not in names:
        raise config_lib.ConfigError(
            f"unknown sweep {name!r}; valid: {', '.join(names) or '(none)'}"
        )
    module = importlib.import_module(f"experiments.sweeps.{name}")
    for field in ("EXPERIMENT", "RUNS"):
        if not hasattr(module, field):
            raise config_lib.ConfigError(f"experiments/sweeps/{name}.py must define {field}")
    seen = set()
    for i, run in enumerate(module.RUNS):
        if "name" not in run or run["name"] in seen:
            raise config_lib.ConfigError(
                f"experiments/sweeps/{name}.py: RUNS[{i}] needs a unique 'name'"
            )
        seen.add(run["name"])
    return module


def parse_shard(text: str) -> tuple[int, int]:
    try:
        return cli.parse_shard(text)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None


def write_table(folder: str, runs: list[dict]) -> str:
    """summary.md and summary.json over the finished runs; returns the markdown."""
    rows = []
    for run in runs:
        path = os.path.join(folder, run["name"], "result.json")
        if os.path.exists(path):
            with open(path) as f:
                rows.append({"name": run["name"], "set": run.get("set", []), **json.load(f)})
    keys = sorted({k for r in rows for k in r if k not in ("name", "set")})
    lines = ["| run | overrides | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        lines.append(f"| {r['name']} | {' '.join(r['set'])} | " + " | ".join(cells) + " |")
    missing = [run["name"] for run in runs if run["name"] not in {r["name"] for r in rows}]
    if missing:
        lines += ["", f"Not finished yet: {', '.join(missing)}"]
    text = "\n".join(lines) + "\n"
    files.atomic_write_text(os.path.join(folder, "summary.md"), text)
    files.atomic_write_json(os.path.join(folder, "summary.json"), rows)
    return text


def run_sweep(
    name: str, shard: tuple[int, int] = (1, 1), root: str = "runs/sweeps", table_only: bool = False
) -> str:
    from slapjax import train

    sweep = load_sweep(name)
    folder = os.path.join(root, name)
    os.makedirs(folder, exist_ok=True)
    i, n = shard
    mine = sweep.RUNS[i - 1 :: n]
    exp_module = config_lib.experiment_module(sweep.EXPERIMENT)
    # Validate every run's overrides before spending time on the first one.
    configs = [
        config_lib.load_experiment(
            sweep.EXPERIMENT, getattr(sweep, "ARG", None), run.get("set", [])
        )
        for run in mine
    ]
    if not table_only:
        for run, config in zip(mine, configs, strict=True):
            workdir = os.path.join(folder, run["name"])
            result = os.path.join(workdir, "result.json")
            if os.path.exists(result):
                print(f"[sweep] {run['name']}: done already, skipping")
                continue
            print(f"[sweep] {run['name']}: {' '.join(run.get('set', []))}", flush=True)
            if hasattr(exp_module, "prepare"):
                exp_module.prepare(config)
            metrics = train.train_and_evaluate(config, workdir)
            os.makedirs(workdir, exist_ok=True)
            files.atomic_write_json(result, metrics)
    return write_table(folder, sweep.RUNS)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--sweep", required=True, help=f"one of: {', '.join(sweep_names())}")
    parser.add_argument("--shard", default="1/1", help="run the i-th of n slices (i/n)")
    parser.add_argument("--root", default="runs/sweeps", help="where sweep folders go")
    parser.add_argument("--table-only", action="store_true", help="only rewrite the table")
    args = parser.parse_args(argv)
    try:
        table = run_sweep(args.sweep, parse_shard(args.shard), args.root, args.table_only)
    except config_lib.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table)
    return 0
