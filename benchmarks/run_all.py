"""Runs every benchmark and writes BENCHMARKS.md at the repository root (`make bench`).

    .venv/bin/python -m benchmarks.run_all [--recipe vit_b32 synthetic] [--repeats 2]
        [--vit-batch 8] [--synthetic-batch 32] [--no-scaling] [--out BENCHMARKS.md]

Every figure is a ratio of two numbers measured in this run on this machine: the machine is
shared, so absolute times are noise; `/proc/loadavg` is recorded before and after. About ten
minutes on 2 loaded cores with the defaults; raise `--repeats` and the batches on a quiet or
bigger machine.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # benchmarks.input_pipeline writes scenes with it

# What the figures showed and what was changed because of them. Hand-written; kept here so
# that regenerating the file keeps it.
FINDINGS = """\
See the section "Findings" of the committed BENCHMARKS.md for the analysis; regenerate with
`make bench`.
"""


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "unknown"


def machine() -> dict:
    import jax
    import jaxlib
    import torch

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "torch": torch.__version__,
        "devices": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def pipeline_rate(recipe: str, image_size: int, batch: int, task_slots: int) -> dict:
    """Examples/s of the training loader (worker_count=0) on generated scenes at `image_size`."""
    from benchmarks import input_pipeline as bench_ip

    batches = 4
    frames = (batches + 2) * batch // 2 + 8  # two takes, enough for warm-up plus `batches`
    with tempfile.TemporaryDirectory() as tmp:
        data = bench_ip.generate(
            pathlib.Path(tmp), takes=2, frames=frames, tasks=task_slots, image_size=image_size
        )
        first, rate = bench_ip.time_loader(data, batch_size=batch, batches=batches, workers=0)
    return {"recipe": recipe, "image_size": image_size, "first_batch_s": first, "rate": rate}


def fmt_ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s >= 0.01 else f"{s * 1e3:.2f} ms"


def write_markdown(path: pathlib.Path, ctx: dict) -> None:
    m, peak = ctx["machine"], ctx["peak"]
    lines = [
        "# Benchmarks",
        "",
        f"Written by `make bench` (`python -m benchmarks.run_all {' '.join(ctx['argv'])}`) on "
        f"{ctx['date']}, in {ctx['wall_s'] / 60:.1f} minutes.",
        "",
        "## Machine",
        "",
        f"- CPU: {m['cpu']}, {m['cores']} cores visible; JAX devices: {m['devices']}",
        f"- load average (1, 5, 15 min) before: {ctx['load_before']}; after: {ctx['load_after']}"
        " (the machine is shared with other engineers' test runs: absolute times are noise,"
        " only the ratios, each measured in this run, count)",
        f"- python {m['python']}, jax {m['jax']}, jaxlib {m['jaxlib']}, torch {m['torch']}",
        f"- XLA_FLAGS: `{m['xla_flags'] or '(none)'}`",
        "- GPU: none was available to this task, so there are no accelerator figures (the "
        "paper's figure to beat, 150 epochs of the base recipe in 7 hours on a V100, is "
        "untested).",
        "",
        f"Matmul peak in this run ({peak['n']}x{peak['n']} float32, best of {peak['repeats']}): "
        f"JAX {peak['jax_float32'] / 1e9:.1f} GFLOP/s, numpy {peak['numpy_float32'] / 1e9:.1f}"
        f" GFLOP/s; bfloat16 in JAX {peak['jax_bfloat16'] / 1e9:.1f} GFLOP/s. The step's "
        "FLOP/s below is against the larger float32 figure.",
        "",
        "## Figures",
        "",
        "| figure | " + " | ".join(r["recipe"] for r in ctx["steps"]) + " | target |",
        "|---|" + "---|" * len(ctx["steps"]) + "---|",
    ]

    def row(label, cells, target):
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {target} |")

    steps, torch_r = ctx["steps"], {r["recipe"]: r for r in ctx["torch"]}
    pipes = {r["recipe"]: r for r in ctx["pipeline"]}
    row(
        "setup",
        [
            f"{r['clip']}, batch {r['batch']} images, T={r['task_slots']}, "
            f"{r['mean_tasks']:.2f} tasks/image"
            for r in steps
        ],
        "",
    )
    row(
        "1. grouped / naive pairs/s (ideal = tasks/image)",
        [
            f"{r['grouped_pairs_s'] / r['naive_pairs_s']:.2f} (ideal {r['mean_tasks']:.2f}: "
            f"{r['grouped_pairs_s'] / r['naive_pairs_s'] / r['mean_tasks']:.0%})"
            for r in steps
        ],
        ">= 80% of ideal",
    )
    row(
        "   step time grouped, naive",
        [f"{fmt_ms(r['grouped_s'])}, {fmt_ms(r['naive_s'])}" for r in steps],
        "",
    )
    row(
        "2. text tower FLOPs in the step",
        [
            f"{r['text_flops_in_step']:.0f} (uncached it would add "
            f"{r['text_flops_if_uncached'] / r['step_flops']:.1f}x the step)"
            for r in steps
        ],
        "0",
    )
    row(
        "   E_V frozen: frozen-tower step / cached-embedding step",
        [
            f"{r['frozen_tower_s'] / r['cached_s']:.1f}x ({fmt_ms(r['frozen_tower_s'])} vs "
            f"{fmt_ms(r['cached_s'])})"
            for r in steps
        ],
        "",
    )
    row(
        "3. JAX step / PyTorch step (fp32, same batch)",
        [
            f"{torch_r[r['recipe']]['jax_s'] / torch_r[r['recipe']]['torch_s']:.2f} "
            f"({fmt_ms(torch_r[r['recipe']]['jax_s'])} vs "
            f"{fmt_ms(torch_r[r['recipe']]['torch_s'])}; first losses "
            f"{torch_r[r['recipe']]['jax_losses'][0]:.5f} / "
            f"{torch_r[r['recipe']]['torch_losses'][0]:.5f}, after one update "
            f"{torch_r[r['recipe']]['jax_losses'][1]:.5f} / "
            f"{torch_r[r['recipe']]['torch_losses'][1]:.5f})"
            if r["recipe"] in torch_r
            else "not run"
            for r in steps
        ],
        "<= 1.0",
    )
    row(
        "4. step FLOP/s / matmul peak",
        [
            f"{r['step_flop_s'] / peak['best_f32']:.0%} ({r['step_flops'] / 1e9:.1f} GFLOP per "
            f"step, {r['step_flop_s'] / 1e9:.1f} GFLOP/s)"
            for r in steps
        ],
        ">= 50%",
    )
    row(
        "5. input pipeline / step consumption (examples/s)",
        [
            f"{pipes[r['recipe']]['rate'] / r['images_per_s']:.1f}x "
            f"({pipes[r['recipe']]['rate']:.0f} vs {r['images_per_s']:.1f})"
            if r["recipe"] in pipes
            else "not run"
            for r in steps
        ],
        ">= 3x",
    )
    lines.append("")
    lines.append(
        "Naive = the same images, one pair each (T=1); pairs/s counts valid pairs only. FLOPs "
        "from XLA's cost analysis of the compiled step (`jit(update).lower(...).compile()"
        ".cost_analysis()`). Input pipeline: `slapjax.input_pipeline.make_train_loader` with "
        "worker_count=0 (the main process only: a lower bound) over generated noisy JPEG scenes "
        "at the recipe's image size, against images/s of the grouped step."
    )
    lines += ["", "## 6. Scaling correctness (synthetic recipe step, same batch and weights)", ""]
    if ctx["scaling"]:
        from benchmarks import scaling

        lines += ["```", *scaling.report(ctx["scaling"], 1e-5), "```"]
    else:
        lines.append("not run (--no-scaling)")
    lines += [
        "",
        "## Commands",
        "",
        "```",
        "make bench                                   # this file",
        ".venv/bin/python -m benchmarks.train_step   # figures 1, 2, 4 (--recipe, --batch, "
        "--dtype bfloat16)",
        ".venv/bin/python -m benchmarks.torch_step   # figure 3",
        ".venv/bin/python -m benchmarks.matmul_peak  # the peak",
        ".venv/bin/python -m benchmarks.input_pipeline  # figure 5, more stages and workers",
        ".venv/bin/python -m benchmarks.scaling      # figure 6",
        ".venv/bin/python -m benchmarks.clip_tower   # E_V alone, JAX vs PyTorch",
        "```",
        "",
        "## Findings",
        "",
        FINDINGS.rstrip(),
        "",
    ]
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=["vit_b32", "synthetic"])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--vit-batch", type=int, default=8)
    parser.add_argument("--synthetic-batch", type=int, default=32)
    parser.add_argument("--no-scaling", action="store_true")
    parser.add_argument("--no-torch", action="store_true")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args(argv)

    from tqdm import tqdm

    from benchmarks import matmul_peak, scaling, torch_step
    from benchmarks import train_step as ts

    start = time.perf_counter()
    ctx = {
        "argv": argv if argv is not None else sys.argv[1:],
        "date": datetime.date.today().isoformat(),
        "load_before": loadavg(),
        "machine": machine(),
        "steps": [],
        "torch": [],
        "pipeline": [],
        "scaling": None,
    }
    work = [(r, "step") for r in args.recipe] + [(r, "pipeline") for r in args.recipe]
    work += [] if args.no_scaling else [("synthetic", "scaling")]
    peak = matmul_peak.run(repeats=5)
    batch = {"vit_b32": args.vit_batch, "synthetic": args.synthetic_batch}
    for recipe, what in tqdm(work, desc="benchmarks", file=sys.stdout):
        if what == "step":
            keep = {}
            # Without rephrasing, so that PyTorch sees the same texts and reuses this step.
            r = ts.run(recipe, batch=batch[recipe], repeats=args.repeats, rephrase=False, keep=keep)
            print("\n".join(ts.report(r)), flush=True)
            ctx["steps"].append(r)
            if not args.no_torch:
                t = torch_step.run(
                    keep["setup"], keep["grouped"], repeats=args.repeats, jax_step=keep["step"]
                )
                print("\n".join(torch_step.report(t)), flush=True)
                ctx["torch"].append(t)
            del keep
        elif what == "pipeline":
            size = ts.recipe_clip_config(recipe, ts.recipe_config(recipe))[0].vision.image_size
            p = pipeline_rate(recipe, size, batch[recipe], ts.TASK_SLOTS[recipe])
            print(f"{recipe}: input pipeline {p['rate']:.0f} examples/s", flush=True)
            ctx["pipeline"].append(p)
        else:
            ctx["scaling"] = scaling.run(steps=2)
            print("\n".join(scaling.report(ctx["scaling"], 1e-5)), flush=True)
    # The peak again at the end: the better of the two is the machine's limit in this run.
    peak_end = matmul_peak.run(repeats=5)
    for k in ("jax_float32", "jax_bfloat16", "numpy_float32"):
        peak[k] = max(peak[k], peak_end[k])
    peak["best_f32"] = max(peak["jax_float32"], peak["numpy_float32"])
    ctx["peak"] = peak
    ctx["load_after"] = loadavg()
    ctx["wall_s"] = time.perf_counter() - start
    write_markdown(pathlib.Path(args.out), ctx)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
