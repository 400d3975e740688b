"""The headline figures of `make bench`: the train step's grouping, text cache, speed against
PyTorch, FLOP/s against the matmul peak, and the input pipeline against the step.

    .venv/bin/python -m benchmarks.headline [--recipe vit_b32 synthetic] [--repeats 5]
        [--vit-batch 8] [--synthetic-batch 32] [--no-torch]

Every figure is a ratio of two numbers measured in this process: the machine is shared, so
absolute times are noise. `benchmarks.run_all` runs it in several processes and gives each
figure as min / median / max over them (`figures`). BENCHMARKS.md says what the figures showed.
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile

from benchmarks import common

BATCH = {"vit_b32": 8, "synthetic": 32, "tiny": 4}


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


def run(
    *,
    recipes=("vit_b32", "synthetic"),
    repeats: int = 5,
    batches: dict | None = None,
    torch: bool = True,
    peak_n: int = 2048,
) -> dict:
    """Figures 1-5 for each recipe; the matmul peak measured before and after (the better
    of the two is the machine's limit in this run)."""
    from benchmarks import matmul_peak, torch_step
    from benchmarks import train_step as ts

    batches = {**BATCH, **(batches or {})}
    ctx = {"recipes": list(recipes), "steps": [], "torch": [], "pipeline": []}
    ctx["load_before"] = " ".join(common.loadavg())
    with common.timer() as wall:
        peak = matmul_peak.run(n=peak_n, repeats=5)
        for recipe in recipes:
            keep = {}
            # Without rephrasing, so that PyTorch sees the same texts and reuses this step.
            r = ts.run(recipe, batch=batches[recipe], repeats=repeats, rephrase=False, keep=keep)
            print("\n".join(ts.report(r)), flush=True)
            ctx["steps"].append(r)
            if torch:
                t = torch_step.run(
                    keep["setup"], keep["grouped"], repeats=repeats, jax_step=keep["step"]
                )
                print("\n".join(torch_step.report(t)), flush=True)
                ctx["torch"].append(t)
            del keep
        for recipe in recipes:
            size = ts.recipe_clip_config(recipe, ts.recipe_config(recipe))[0].vision.image_size
            p = pipeline_rate(recipe, size, batches[recipe], ts.TASK_SLOTS[recipe])
            print(f"{recipe}: input pipeline {p['rate']:.0f} examples/s", flush=True)
            ctx["pipeline"].append(p)
        peak_end = matmul_peak.run(n=peak_n, repeats=5)
    for k in ("jax_float32", "jax_bfloat16", "numpy_float32"):
        peak[k] = max(peak[k], peak_end[k])
    peak["best_f32"] = max(peak["jax_float32"], peak["numpy_float32"])
    ctx["peak"] = peak
    ctx["load_after"] = " ".join(common.loadavg())
    ctx["wall_s"] = wall.s
    ctx["machine"] = common.machine()
    return ctx


def _best_step_s(ctx: dict, r: dict) -> float:
    # The same compiled step on the same batch is timed twice (figures 1 and 3); load swings
    # between the two, so the faster one is nearer what the machine can do.
    t = {x["recipe"]: x for x in ctx["torch"]}.get(r["recipe"])
    return min(r["grouped_s"], t["jax_s"]) if t else r["grouped_s"]


def figures(ctx: dict) -> dict:
    """{figure: number} per recipe: what `run_all` spreads over processes."""
    out = {}
    torch_r = {t["recipe"]: t for t in ctx["torch"]}
    pipes = {p["recipe"]: p for p in ctx["pipeline"]}
    for r in ctx["steps"]:
        name = r["recipe"]
        out[f"{name}: 1. grouped / naive, of ideal"] = (
            r["grouped_pairs_s"] / r["naive_pairs_s"] / r["mean_tasks"]
        )
        out[f"{name}: step s"] = r["grouped_s"]
        out[f"{name}: 2. frozen tower / cached step"] = r["frozen_tower_s"] / r["cached_s"]
        if name in torch_r:
            t = torch_r[name]
            out[f"{name}: 3. JAX step s"] = t["jax_s"]
            out[f"{name}: 3. PyTorch step s (faster AdamW)"] = t["torch_best_s"]
            out[f"{name}: 3. JAX / PyTorch"] = t["jax_s"] / t["torch_best_s"]
            out[f"{name}: 3. JAX / PyTorch foreach"] = t["jax_s"] / t["torch_s"]
        out[f"{name}: 4. FLOP/s / peak"] = (
            r["step_flops"] / _best_step_s(ctx, r) / ctx["peak"]["best_f32"]
        )
        if name in pipes:
            out[f"{name}: 5. pipeline / step"] = pipes[name]["rate"] / r["images_per_s"]
    return out


def fmt_ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s >= 0.01 else f"{s * 1e3:.2f} ms"


def markdown(ctx: dict) -> str:
    """The figures table and the step's split (3a) of one process's measurement."""
    peak, m = ctx["peak"], ctx["machine"]
    lines = [
        f"Machine: {common.machine_line(m)}. Load average (1, 5, 15 min) before: "
        f"{ctx['load_before']}; after: {ctx['load_after']}; {ctx['wall_s'] / 60:.1f} minutes.",
        "",
        f"Matmul peak in this run ({peak['n']}x{peak['n']} float32, best of {peak['repeats']}): "
        f"JAX {peak['jax_float32'] / 1e9:.1f} GFLOP/s, numpy {peak['numpy_float32'] / 1e9:.1f}"
        f" GFLOP/s; bfloat16 in JAX {peak['jax_bfloat16'] / 1e9:.1f} GFLOP/s. The step's "
        "FLOP/s below is against the larger float32 figure.",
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

    def fig3(t):
        return (
            f"{t['jax_s'] / t['torch_best_s']:.2f} ({fmt_ms(t['jax_s'])} vs "
            f"{fmt_ms(t['torch_best_s'])}, the faster of AdamW foreach {fmt_ms(t['torch_s'])} "
            f"and fused {fmt_ms(t['torch_fused_s'])}; against foreach "
            f"{t['jax_s'] / t['torch_s']:.2f}; first losses {t['jax_losses'][0]:.5f} / "
            f"{t['torch_losses'][0]:.5f}, after one update {t['jax_losses'][1]:.5f} / "
            f"{t['torch_losses'][1]:.5f})"
        )

    row(
        "3. JAX step / PyTorch step (fp32, same batch)",
        [fig3(torch_r[r["recipe"]]) if r["recipe"] in torch_r else "not run" for r in steps],
        "<= 1.0",
    )

    def best_step_s(r):
        return _best_step_s(ctx, r)

    row(
        "4. step FLOP/s / matmul peak",
        [
            f"{r['step_flops'] / best_step_s(r) / peak['best_f32']:.0%} "
            f"({r['step_flops'] / 1e9:.1f} GFLOP per step, "
            f"{r['step_flops'] / best_step_s(r) / 1e9:.1f} GFLOP/s)"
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
        "at the recipe's image size, against images/s of the grouped step. Figure 4 uses the "
        "faster of the two timings of the same compiled grouped step (figures 1 and 3) and the "
        "better of the peaks measured at the start and the end of the run."
    )
    lines += ["", "### 3a. Where the step's time goes (same run as figure 3)", ""]
    lines += [
        "| recipe | part | JAX | PyTorch (AdamW foreach) | JAX / PyTorch |",
        "|---|---|---|---|---|",
    ]
    from benchmarks import torch_step

    for t in ctx["torch"]:
        jax_split = torch_step.split(t, "jax", t["jax_s"])
        torch_split = torch_step.split(t, "torch", t["torch_s"])
        if not (jax_split and torch_split):
            continue
        for part in jax_split:
            lines.append(
                f"| {t['recipe']} | {part} | {fmt_ms(jax_split[part])} | "
                f"{fmt_ms(torch_split[part])} | "
                f"{jax_split[part] / max(torch_split[part], 1e-9):.2f} |"
            )
    lines += [
        "",
        "Forward: the loss alone (PyTorch recording autograd, as in training); backward: "
        "forward+backward minus forward; optimizer: the whole step minus forward+backward "
        "(clipping, AdamW, and in JAX the gradient-norm metric). Each is a difference of two "
        "fastest-of-N timings, so small parts carry the noise of large ones.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=["vit_b32", "synthetic"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--vit-batch", type=int, default=BATCH["vit_b32"])
    parser.add_argument("--synthetic-batch", type=int, default=BATCH["synthetic"])
    parser.add_argument("--no-torch", action="store_true")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    batches = {"vit_b32": args.vit_batch, "synthetic": args.synthetic_batch}
    ctx = run(recipes=args.recipe, repeats=args.repeats, batches=batches, torch=not args.no_torch)
    text = markdown(ctx)
    print(text)
    return common.finish(args, "headline", ctx, text)


if __name__ == "__main__":
    main()
