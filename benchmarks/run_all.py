"""Runs every benchmark and writes BENCHMARKS.md at the repository root (`make bench`).

    .venv/bin/python -m benchmarks.run_all [--recipe vit_b32 synthetic] [--repeats 5]
        [--vit-batch 8] [--synthetic-batch 32] [--no-scaling] [--out BENCHMARKS.md]

Every figure is a ratio of two numbers measured in this run on this machine: the machine is
shared, so absolute times are noise; `/proc/loadavg` is recorded before and after. About ten
minutes on 2 loaded cores with the defaults; raise `--repeats` and the batches on a quiet or
bigger machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import sys
import tempfile
import time

from benchmarks import timing

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # benchmarks.input_pipeline writes scenes with it

# What the figures showed and what was changed because of them. Hand-written; kept here so
# that regenerating the file keeps it.
FINDINGS = """\
Session 2 reran everything on a quiet machine (load about 1-2 on 2 cores: the benchmark alone)
after the changes below; the table above is the second of two such runs, and ranges below are
over both (plus one standalone `benchmarks.torch_step` run for figure 3). Since the machine's
noise comes in bursts that only ever add time, every timing is now the fastest of its repeats
rather than the median (across runs, medians of 3-5 repeats of the same ViT-B/32 step ranged
1.3-1.9 s, the fastest repeats 1.16-1.33 s).

**1. Grouped examples.** For ViT-B/32 the tower is ~99% of the step's FLOPs, so one image with
all its tasks costs about what one image with one task costs: the grouped batch reaches
100-105% of the ideal (mean tasks per image). For the synthetic recipe the width-256 head runs
once per pair, a small share of the step (102-107%). The head's first layer is split
(image part once per image, text part once per task string); what is left per pair is the
3 x 256 x 256 MLP.

**2. Text tower.** Zero FLOPs in the step: the traced step's cost analysis is the same with and
without the text tower's weights in the state (nothing reads them; `tests/test_train.py`
checks the same on the HLO). Running it per pair instead would cost 2 to 3 times the whole
step. With E_V frozen, the cached-embedding step is head-only: 40 to 45x cheaper than running
the frozen ViT-B/32 tower in the step.

**3. JAX against PyTorch (fp32).** Both start from the same weights and agree on the loss
before and after one AdamW update to 6 decimals. PyTorch runs with its default AdamW (the
multi-tensor "foreach" one) and with `fused=True`, the faster of the two being the reference.
Profiling the JAX step per op (`jax.profiler` trace, grouped by the HLO's op names) and
splitting both steps into forward, backward and optimizer (section 3a) found:

- *The optimizer was the largest gap.* optax's `chain(clip_by_global_norm, multi_transform(
  adamw...))` compiled to separate loops that materialised the clipped gradients and the
  update tree: 250-285 ms per update over ViT-B/32's 88.9M parameters, against 125-130 ms for
  the same arithmetic written as one expression per parameter (`slapjax/optim.py`, checked
  against the optax chain in `tests/test_optim.py`), 106-108 ms for PyTorch's fused AdamW and
  268-284 ms for its default one (section 3c). The trainer now
  uses the fused one; the parameter norm (another full read of the weights) moved out of the
  step to the log interval; the ViT patch embedding became a matmul (XLA's strided-convolution
  kernel gradient was 2x slower).
- *What is left is the matmul kernels.* Section 3b times the step's matmuls alone: XLA's CPU
  dot (YNNPACK in jaxlib 0.10.2) reaches 60-90% of MKL's GFLOP/s at ViT-B/32's sizes (one
  layer's matmuls 1.27-1.34x PyTorch's time) and 45-80% at the synthetic model's small ones
  (1.62-1.89x), worst for the weight gradients x^T @ dy with a long contraction (about 2x). The
  whole ViT-B/32 step is closer (backward 1.04-1.17x) because XLA wins back time on the fused
  elementwise work (optimizer 0.6x PyTorch's default one).

Result (three runs): ViT-B/32 JAX/PyTorch 0.92-0.98 against PyTorch's default AdamW and
1.05-1.14 against its fused AdamW (before this work: 1.06-1.11 against the default); the
synthetic step 1.28-1.39 against the default and 1.44-1.49 against fused (its backward is 2.1x
PyTorch's: the small-matmul kernels). Target <= 1.0: met against default PyTorch for the
paper's recipe, not against fused AdamW, not for the synthetic model. Not closable from the
model code: none of the dot back-ends jaxlib 0.10.2 offers
(`--xla_cpu_experimental_ynn_fusion_type=-dot` for Eigen,
`--xla_cpu_experimental_xnn_fusion_type=dot`, `--xla_cpu_experimental_onednn_fusion_type=dot`,
`--xla_cpu_use_onednn=true`) matched MKL at these shapes, each measured on the step's matmul
shapes and on the synthetic step in its own process, and neither did a fused QKV projection,
heads-first attention layouts, `jax.nn.dot_product_attention` or splitting the weight
gradient's contraction (all within 15% of each other, inside the noise).

**4. FLOP/s against the matmul peak.** The ViT-B/32 step reaches 64-65% of the float32
2048^2 matmul peak measured in the same run (target 50%: met; it was 47-58% before the
optimizer change). The small synthetic model reaches 27-30%: its matmuls are small (width 128,
section 3b shows XLA's dot at 100-230 GFLOP/s there) and LayerNorm, activations and softmax
are a larger share.

**XLA CPU flags.** Besides the dot back-ends above,
`--xla_cpu_enable_concurrency_optimized_scheduler=false`,
`--xla_cpu_use_thunk_runtime=false`, `--xla_cpu_use_fusion_emitters=false`,
`--xla_cpu_multi_thread_eigen=false`, `--xla_cpu_use_xnnpack=false` and
`--xla_cpu_enable_fast_math=true` moved the synthetic step's ratio by less than the run-to-run
spread; none is set.

**bfloat16.** This CPU has AMX-BF16. PyTorch's bfloat16 2048^2 matmul ran ~4x its float32
one through oneDNN/AMX; JAX's bfloat16 matmul is no faster than its float32 one with any of
the flags above (XLA's CPU dot does not reach AMX in this jaxlib). So `model.dtype=bfloat16`
buys nothing on this CPU; it remains the right setting on accelerators.

**Recompiles and buffers.** The trainer's step is traced once per batch shape (asserted by
`benchmarks.train_step` over repeated calls with the state donated), the state is donated
(`donate_argnums=(0,)` in `slapjax.train`; the compiled step aliases every state buffer to its
output, no copies), and the pair mask is built on the host.

**5. Input pipeline.** `make_train_loader` with worker_count=0 (main process only) keeps far
ahead of the ViT-B/32 step and 4.6-6.9x ahead of the synthetic step (target 3x: met). The step is
dispatched asynchronously, so decoding the next batch overlaps the current step;
`data.worker_count>0` moves decoding to other processes.

**6. Scaling.** 1, 2, 4 and 8 fake CPU devices and a two-process `jax.distributed` job (each
process feeding its half of the batch) give the same losses as one device within 1e-5.
"""


def loadavg() -> str:
    return " ".join(timing.loadavg())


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
        # The same compiled step on the same batch is timed twice (figures 1 and 3); load
        # swings between the two, so the faster one is nearer what the machine can do.
        t = torch_r.get(r["recipe"])
        return min(r["grouped_s"], t["jax_s"]) if t else r["grouped_s"]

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
    lines += ["", "## 3a. Where the step's time goes (same run as figure 3)", ""]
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
    if ctx.get("gemm"):
        lines += ["", "## 3b. The step's matmuls alone: XLA's CPU dot against MKL", ""]
        lines += [
            "| recipe | matmul | pass | m x k x n | JAX GFLOP/s | PyTorch GFLOP/s | "
            "JAX / PyTorch |",
            "|---|---|---|---|---|---|---|",
        ]
        for g in ctx["gemm"]:
            for q in g["rows"]:
                lines.append(
                    f"| {g['recipe']} | {q['name']} | {q['pass']} | {q['m']}x{q['k']}x{q['n']} | "
                    f"{q['flops'] / q['jax_s'] / 1e9:.0f} | {q['flops'] / q['torch_s'] / 1e9:.0f} "
                    f"| {q['jax_s'] / q['torch_s']:.2f} |"
                )
            lines.append(
                f"| {g['recipe']} | one encoder layer (projections x4) | all | | | | "
                f"**{g['jax_s'] / g['torch_s']:.2f}** |"
            )
        lines += [
            "",
            "`python -m benchmarks.gemm`: each matmul jitted alone in JAX and as `torch.matmul` "
            "(transposes as views), float32, at the step's sizes (m = images x tokens), "
            "fastest of the repeats.",
        ]
    if ctx.get("optimizer"):
        r = ctx["optimizer"]
        lines += ["", "## 3c. The optimizer update alone (ViT-B/32, all parameters trained)", ""]
        lines += ["| update | time | GB/s at one pass | x the fused |", "|---|---|---|---|"]
        fused = r["times"]["fused (slapjax.optim)"]
        for name, t in r["times"].items():
            lines.append(
                f"| {name} | {fmt_ms(t)} | {7 * 4 * r['params'] / t / 1e9:.1f} | {t / fused:.2f} |"
            )
        lines += [
            "",
            f"`python -m benchmarks.optimizer`: clipping plus AdamW over {r['params'] / 1e6:.1f}M "
            "parameters with the same gradients; one pass = reading param, grad and both "
            "moments and writing param and moments once.",
        ]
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
        ".venv/bin/python -m benchmarks.torch_step   # figure 3 and 3a",
        ".venv/bin/python -m benchmarks.gemm         # 3b, the matmul kernels alone",
        ".venv/bin/python -m benchmarks.optimizer    # 3c, the AdamW update alone",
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
    lines += ["", KEPT_MARKER, "", kept_sections(path)]
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines).rstrip() + "\n")
    os.replace(tmp, path)


# Sections measured by benchmarks that `make bench` does not run (the HTTP service, compile
# times of scanned towers, ...) sit below this line, each written from its own command's
# output; regenerating the file keeps them as they are.
KEPT_MARKER = "<!-- Sections below come from their own commands; make bench keeps them. -->"


def kept_sections(path: pathlib.Path) -> str:
    """The text below KEPT_MARKER in the current file ("" when there is none)."""
    if not path.exists():
        return ""
    text = path.read_text()
    return text.split(KEPT_MARKER, 1)[1].strip() + "\n" if KEPT_MARKER in text else ""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=["vit_b32", "synthetic"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--vit-batch", type=int, default=8)
    parser.add_argument("--synthetic-batch", type=int, default=32)
    parser.add_argument("--no-scaling", action="store_true")
    parser.add_argument("--no-torch", action="store_true")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--save-json", default=None, help="also save the raw figures here")
    parser.add_argument(
        "--from-json", default=None, help="only re-render --out from figures saved earlier"
    )
    args = parser.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            write_markdown(pathlib.Path(args.out), json.load(f))
        print(f"wrote {args.out}")
        return 0

    from tqdm import tqdm

    from benchmarks import gemm, matmul_peak, optimizer, scaling, torch_step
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
        "gemm": [],
        "optimizer": None,
    }
    work = [(r, "step") for r in args.recipe] + [(r, "pipeline") for r in args.recipe]
    work += [] if args.no_torch else [(r, "gemm") for r in args.recipe]
    work += [("vit_b32", "optimizer")] if "vit_b32" in args.recipe and not args.no_torch else []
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
        elif what == "optimizer":
            ctx["optimizer"] = optimizer.run(recipe)
            print("\n".join(optimizer.report(ctx["optimizer"])), flush=True)
        elif what == "gemm":
            g = gemm.run(recipe, batch=batch[recipe])
            print("\n".join(gemm.report(g)), flush=True)
            ctx["gemm"].append(g)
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
    if args.save_json:
        with open(args.save_json, "w") as f:
            json.dump(ctx, f, indent=1, default=float)
    write_markdown(pathlib.Path(args.out), ctx)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
