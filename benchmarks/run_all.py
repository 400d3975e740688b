"""Runs the benchmarks of `REGISTRY` and writes their sections of BENCHMARKS.md (`make bench`).

    .venv/bin/python -m benchmarks.run_all [--only NAME ...] [--processes 3] [--tiny]
        [--out BENCHMARKS.md] [--json-dir runs/benchmarks]

Each benchmark is a module with `run(**kwargs) -> result` (JSON-able), `markdown(result)`
and `figures(result) -> {figure: number}`; `REGISTRY` names them with the arguments
`make bench` gives them and the tiny ones the suite runs them at
(`tests/test_benchmarks_run.py`). With `--processes N` every benchmark runs in N fresh
interpreters, one after another, and its section gains a table of each figure as median
(min-max) over them with the load average each process ended at: one process's speed is one
draw (BENCHMARKS.md: the ViT-B/32 step is bimodal across processes). The section's detail is
the process whose first figure is the median one.

BENCHMARKS.md is hand-written except between `<!-- begin NAME -->` and `<!-- end NAME -->`,
which this command rewrites for the benchmarks it ran (a section not there yet is appended);
the findings around them are kept as they are.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib
import json
import pathlib
import re
import sys

from benchmarks import common
from slapjax import files

REPO = common.REPO


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """One benchmark: `module.<run>(**args)`, `module.markdown`, `module.figures`."""

    module: str
    title: str
    args: dict  # what `make bench` runs
    tiny: dict  # what the suite runs: seconds, not minutes
    run: str = "run"  # the module's function returning the result
    in_make_bench: bool = True
    needs: tuple[str, ...] = ()  # arguments the caller supplies (an export folder)

    def load(self):
        return importlib.import_module(f"benchmarks.{self.module}")

    def measure(self, **extra) -> dict:
        return getattr(self.load(), self.run)(**{**self.args, **extra})

    def measure_tiny(self, **extra) -> dict:
        return getattr(self.load(), self.run)(**{**self.tiny, **extra})


TINY_RECIPE = {"recipes": ("tiny",)}
REGISTRY = {
    "headline": Benchmark(
        "headline",
        "Figures: the train step, against PyTorch, the peak and the input pipeline",
        {"recipes": ("vit_b32", "synthetic"), "repeats": 5},
        {**TINY_RECIPE, "repeats": 1, "peak_n": 128},
    ),
    "gemm": Benchmark(
        "gemm",
        "3b. The step's matmuls alone: XLA's CPU dot against MKL",
        {"recipes": ("vit_b32", "synthetic")},
        {**TINY_RECIPE, "repeats": 1},
        run="run_recipes",
    ),
    "optimizer": Benchmark(
        "optimizer",
        "3c. The optimizer update alone (ViT-B/32, all parameters trained)",
        {"recipe": "vit_b32"},
        {"recipe": "tiny", "repeats": 1},
    ),
    "scaling": Benchmark(
        "scaling",
        "6. Scaling correctness (synthetic recipe step, same batch and weights)",
        {"steps": 2},
        {"steps": 1, "devices": (1, 2), "recipe": "tiny"},
        run="run_report",
    ),
    "accelerator": Benchmark(
        "accelerator",
        "Accelerator: the base recipe's step, the data caches, projected 150-epoch times",
        {"small": True},
        {"batch": 2, "repeats": 1, "presets": ("tiny",), "dtypes": ("float32",)},
    ),
    "train_step": Benchmark(
        "train_step",
        "The train step alone (figures 1, 2)",
        {"recipes": ("vit_b32", "synthetic")},
        {**TINY_RECIPE, "repeats": 1},
        run="run_recipes",
        in_make_bench=False,
    ),
    "torch_step": Benchmark(
        "torch_step",
        "JAX against PyTorch alone (figure 3)",
        {"recipes": ("vit_b32", "synthetic")},
        {**TINY_RECIPE, "repeats": 1, "phases": False},
        run="run_recipes",
        in_make_bench=False,
    ),
    "matmul_peak": Benchmark(
        "matmul_peak", "The matmul peak", {}, {"n": 64, "repeats": 1}, in_make_bench=False
    ),
    "clip_tower": Benchmark(
        "clip_tower",
        "E_V alone, JAX against PyTorch",
        {"preset": "vit_b32"},
        {"preset": "tiny", "batch": 2, "repeats": 1},
        in_make_bench=False,
    ),
    "input_pipeline": Benchmark(
        "input_pipeline",
        "The grain loader against worker_count",
        {},
        dict(workers=(0, 1), batch_size=4, batches=2, takes=2, frames=8, tasks=2, image_size=32),
        in_make_bench=False,
    ),
    "prepare_scale": Benchmark(
        "prepare_scale",
        "Preparing at dataset scale",
        {},
        {"takes": 1, "seconds": 8.0, "fps": 10.0, "size": 64, "jobs": (1,)},
        in_make_bench=False,
    ),
    "model_scale": Benchmark(
        "model_scale",
        "Model scale: memory per device on a 2-D mesh",
        {},
        {"preset": "tiny", "time_preset": "tiny", "time_batch": 2, "repeats": 1},
        in_make_bench=False,
    ),
    "compile_scan": Benchmark(
        "compile_scan",
        "Scanned CLIP towers: compile time, step time, activation memory",
        {"presets": ("vit_b32", "vit_l14")},
        {"presets": ("tiny",), "repeats": 1, "compile_repeats": 1, "batch": 1},
        run="run_report",
        in_make_bench=False,
    ),
    "compile_breakdown": Benchmark(
        "compile_breakdown",
        "Where compile time goes",
        {"presets": ("vit_b32", "vit_l14_336")},
        {"presets": ("tiny",)},
        run="run_report",
        in_make_bench=False,
    ),
    "serve_load": Benchmark(
        "serve_load",
        "Serving: the reference service under load",
        {},
        dict(concurrency=[1, 2], requests=4, seconds=2.0, rounds=1, images=2, direct_calls=3),
        in_make_bench=False,
        needs=("export",),
    ),
    "backends": Benchmark(
        "backends",
        "On a robot: torch against onnxruntime, the predictor and the service",
        {},
        dict(calls=3, concurrency=[1, 2], requests=4, seconds=2.0, rounds=1, images=2),
        in_make_bench=False,
        needs=("export",),  # made with --format both
    ),
}


# =============================================================================
# Across processes
# =============================================================================


def measure(name: str, processes: int, *, tiny: bool = False, extra: dict | None = None):
    """(the result shown, figures as {figure: spread}, each process's load average)."""
    bench = REGISTRY[name]
    if processes <= 1:
        result = bench.measure_tiny(**(extra or {})) if tiny else bench.measure(**(extra or {}))
        figs = bench.load().figures(result)
        return result, {k: common.spread([v]) for k, v in figs.items()}, [common.loadavg()]
    argv = ["benchmarks.run_all", "--child", name, *(["--tiny"] if tiny else [])]
    if extra:
        argv += ["--extra", json.dumps(extra)]
    runs = common.over_processes(argv, processes)
    figs = [r["figures"] for r in runs]
    spreads = common.spreads(figs)
    # The detail shown: the process whose first figure is the median one.
    first = next(iter(spreads), None)
    if first is None:
        shown = runs[0]
    else:
        ordered = sorted(runs, key=lambda r: r["figures"][first])
        shown = ordered[len(ordered) // 2]
    return shown["result"], spreads, [r["loadavg"] for r in runs]


def _child(name: str, tiny: bool, extra: dict, json_out: str) -> None:
    bench = REGISTRY[name]
    result = bench.measure_tiny(**extra) if tiny else bench.measure(**extra)
    out = {
        "result": result,
        "figures": bench.load().figures(result),
        "loadavg": common.loadavg(),
    }
    files.atomic_write_text(json_out, json.dumps(out, default=common._json_default))


# =============================================================================
# BENCHMARKS.md
# =============================================================================


def section(name: str, result: dict, spreads: dict, loads: list, command: str) -> str:
    """The generated text of one benchmark: its markdown and its figures over processes."""
    bench = REGISTRY[name]
    lines = [
        f"<!-- begin {name} -->",
        f"## {bench.title}",
        "",
        f"Written by `{command}` on {datetime.date.today().isoformat()}.",
        "",
    ]
    n = max((s["n"] for s in spreads.values()), default=1)
    if n > 1:
        lines += [
            f"Each figure over {n} processes, one after another: median (min-max). Load "
            "average (1, 5, 15 min) at the end of each process: "
            + "; ".join(" ".join(load) for load in loads)
            + ".",
            "",
            "| figure | median | min | max |",
            "|---|---|---|---|",
        ]
        for k, s in spreads.items():
            lines.append(f"| {k} | {s['median']:.4g} | {s['min']:.4g} | {s['max']:.4g} |")
        lines += ["", "The median process's detail:", ""]
    lines += [bench.load().markdown(result).rstrip(), f"<!-- end {name} -->"]
    return "\n".join(lines)


SECTION = re.compile(r"<!-- begin (\S+) -->.*?<!-- end \1 -->", re.S)


def update_sections(text: str, sections: dict[str, str]) -> str:
    """`text` with each `<!-- begin NAME -->...<!-- end NAME -->` of `sections` replaced
    (appended when absent); everything else kept."""
    left = dict(sections)

    def replace(m):
        return left.pop(m.group(1), m.group(0))

    text = SECTION.sub(replace, text)
    for body in left.values():
        text = text.rstrip() + "\n\n" + body + "\n"
    return text


def sections_of(text: str) -> dict[str, str]:
    """{NAME: the section's text, markers included}."""
    return {m.group(1): m.group(0) for m in SECTION.finditer(text)}


# =============================================================================
# Command line
# =============================================================================


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--only", nargs="+", default=None, choices=sorted(REGISTRY),
        help="benchmarks to run (default: those make bench runs)",
    )  # fmt: skip
    parser.add_argument("--processes", type=int, default=1, help="fresh processes per benchmark")
    parser.add_argument("--tiny", action="store_true", help="the suite's sizes: a smoke check")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--json-dir", default=None, help="also save each result as NAME.json")
    parser.add_argument("--extra", default="{}", help="JSON arguments for the benchmark's run")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json-out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    extra = json.loads(args.extra)
    if args.child:
        _child(args.child, args.tiny, extra, args.json_out)
        return 0
    names = args.only or [n for n, b in REGISTRY.items() if b.in_make_bench]
    for name in names:
        missing = [k for k in REGISTRY[name].needs if k not in extra]
        if missing:
            parser.error(f"{name} needs --extra '{{\"{missing[0]}\": ...}}'")
    command = "python -m benchmarks.run_all " + " ".join(argv if argv is not None else sys.argv[1:])
    out = pathlib.Path(args.out)
    for name in names:
        print(f"== {name}", flush=True)
        result, spreads, loads = measure(name, args.processes, tiny=args.tiny, extra=extra)
        if args.json_dir:
            common.write_report(
                args.json_dir, name, {"result": result, "figures": spreads, "loadavg": loads}
            )
        text = out.read_text() if out.exists() else "# Benchmarks\n"
        body = section(name, result, spreads, loads, command.strip())
        # Written after each benchmark: a run stopped half-way keeps what it measured.
        files.atomic_write_text(out, update_sections(text, {name: body}))
        print(f"wrote the {name} section of {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
