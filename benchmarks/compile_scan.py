"""Compile time and step time of CLIP image towers, unrolled against scanned (`scan_layers`).

    .venv/bin/python -m benchmarks.compile_scan [--small] [--presets vit_b32 vit_l14]
        [--batch 2] [--repeats 3] [--compile-repeats 2] [--remat none] [--program tower]
        [--layers 6 12 24 48] [--dtype float32]
        [--out runs/benchmarks/compile_scan.json]

For each preset, the program measured is one jitted forward+backward of the image tower E_V
(gradient of the mean squared projected embedding with respect to every vision parameter),
built twice from the same weights: per-layer (`encoder/layers_N`) and scanned
(`encoder/layers`, stacked with `slapjax.clip.stack_layers`). Measured per variant:

* lower: tracing to StableHLO (`jit(...).lower`), and the HLO text's size;
* compile: `lowered.compile()`, XLA's optimisation and code generation, which is what grows
  with depth when every layer is its own copy in the program. Both are the fastest of
  `--compile-repeats`, with JAX's caches cleared before each;
* step: the fastest of `--repeats` calls of the compiled program (the machine's noise only
  adds time), the repeats of all variants interleaved so a burst of load hits them alike;
  also the process CPU seconds of that call (all threads), which other processes' load
  disturbs less than wall time;
* temp memory: the compiled program's scratch bytes (`memory_analysis`), i.e. activations.

Every ratio is of two numbers from this run. `--remat full dots` adds scanned variants with
those policies. `--small` is a quick run: both presets with their depth kept (12 and 24
layers, which is what compile time depends on) but width and image size shrunk, batch 1.
Weights are random (from the shapes, no init compile): the figures are times, not outputs.

`--program train` measures the trainer's whole update instead (the issue's figure): the base
recipe with E_V trained and the preset's towers (`benchmarks.model_scale.setup`: the same
`trainable_mask`, AdamW and `make_update` as `slapjax.train`, 8 task slots per image, the text
tables cached), jitted with the state donated. Lowering then includes tracing the optimizer
over every parameter leaf: 16 per layer unrolled, 16 per tower scanned. `--program tower
train` runs both. `--dtype` is the train program's `model.dtype` (float32 by default; on a GPU
or TPU the figure that counts is bfloat16's).

On an accelerator (the check left for a session that is lent one):

    python -m benchmarks.compile_scan --program train --presets vit_b32 vit_l14_336 \
        --remat none dots --batch 8 --dtype bfloat16 --compile-repeats 1 --repeats 5
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import pathlib
import time

from benchmarks import common
from slapjax import files


def variant_label(remat: str) -> str:
    """The name of the scanned variant with `remat`: "scanned" or "scanned_remat_<policy>"."""
    return "scanned" if remat == "none" else f"scanned_remat_{remat}"


def _small(config):
    # Same depth and heads; a quarter of the width and a 112-px image keep every step fast.
    vision = dataclasses.replace(
        config.vision,
        hidden_size=config.vision.hidden_size // 4,
        intermediate_size=config.vision.intermediate_size // 4,
        image_size=config.vision.patch_size * 4,
    )
    return config.replace(vision=vision, projection_dim=config.projection_dim // 4)


def _vision_params(config, seed: int):
    """Random float32 vision-side params in the per-layer layout, as numpy arrays."""
    import jax
    import numpy as np

    import slapjax.clip as clip

    shapes = clip.param_shapes(config)
    vision = {k: shapes[k] for k in ("vision_model", "visual_projection")}
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: rng.normal(0, 0.02, s.shape).astype(np.float32), vision)


def _variant(config, params, pixels, compile_repeats: int):
    """Lowers and compiles one forward+backward; returns its figures and the executable."""
    import jax
    import jax.numpy as jnp

    import slapjax.clip as clip

    loss = lambda p, x: jnp.mean(clip.encode_image(p, config, x) ** 2)
    return _lower_and_compile(
        lambda: jax.jit(jax.value_and_grad(loss)), (params, pixels), compile_repeats
    )


def _lower_and_compile(make_jitted, args, compile_repeats: int):
    """(figures, executable): lowering and compiling `make_jitted()` on `args`, the fastest of
    `compile_repeats` with JAX's caches cleared before each (or the second is a cache hit)."""
    import jax

    lower_s, compile_s = [], []
    for _ in range(compile_repeats):
        jax.clear_caches()
        with common.timer() as lower:
            lowered = make_jitted().lower(*args)
        with common.timer() as compile_time:
            compiled = lowered.compile()
        lower_s.append(lower.s)
        compile_s.append(compile_time.s)
    memory = compiled.memory_analysis()
    figures = {
        "lower_s": min(lower_s),
        "compile_s": min(compile_s),
        "lower_all_s": lower_s,
        "compile_all_s": compile_s,
        "hlo_chars": len(lowered.as_text()),
        "temp_bytes": int(getattr(memory, "temp_size_in_bytes", 0) or 0) if memory else None,
    }
    return figures, compiled


def _train_variant(
    preset: str, remat: str | None, batch: int, compile_repeats: int, seed: int, dtype: str
):
    """The trainer's update for `preset` (unrolled when `remat` is None): its figures, the
    compiled step and a (state, batch, rng) to call it with."""
    import jax
    import numpy as np

    from benchmarks import model_scale

    overrides = [f"model.dtype={dtype}"]
    if remat is not None:
        overrides += ["model.scan_layers=True", f"model.remat={remat}"]
    _, clip_config, state, update = model_scale.setup(preset, overrides)
    shapes = model_scale.batch_shapes(clip_config, batch)
    rng = jax.random.key(0)
    figures, compiled = _lower_and_compile(
        lambda: jax.jit(update, donate_argnums=(0,)), (state, shapes, rng), compile_repeats
    )
    figures["param_leaves"] = len(jax.tree.leaves(state.params))
    r = np.random.default_rng(seed)
    real = model_scale.random_state(state, r)
    data = model_scale.random_batch(clip_config, batch, r)
    return figures, compiled, [real, jax.device_put(data), rng]


def run_train(
    presets,
    batch: int,
    repeats: int,
    compile_repeats: int,
    remats,
    seed: int = 0,
    dtype: str = "float32",
) -> dict:
    """`run` for the trainer's update: the unrolled step against each scanned remat."""
    import jax

    import slapjax.clip as clip

    results = {}
    for name in presets:
        variants = {"unrolled": None, **{variant_label(remat): remat for remat in remats}}

        def step(compiled, args):
            args[0], metrics = compiled(*args)  # the state is donated: carry the new one
            jax.block_until_ready(metrics)

        figures, calls = {}, {}
        for label, remat in variants.items():
            print(f"{name} train step: compiling {label} ...", flush=True)
            figures[label], compiled, args = _train_variant(
                name, remat, batch, compile_repeats, seed, dtype
            )
            calls[label] = functools.partial(step, compiled, args)
            calls[label]()  # first call: allocations, not the step's cost
            print(f"{name}: {label} compiled in {figures[label]['compile_s']:.1f} s", flush=True)
        _ratios(figures, *common.interleaved(calls, repeats))
        results[name] = _entry("train", clip.preset(name), figures)
        del calls
    return results


def _entry(program: str, config, figures: dict) -> dict:
    import slapjax.clip as clip

    return {
        "program": program,
        "layers": config.vision.num_hidden_layers,
        "width": config.vision.hidden_size,
        "image_size": config.vision.image_size,
        "vision_params": clip.param_counts(config)["vision"],
        "variants": figures,
    }


def _ratios(figures: dict, steps: dict, cpu: dict) -> None:
    """Adds each variant's fastest step and its ratios against the unrolled variant."""
    for label in figures:
        figures[label]["step_s"] = min(steps[label])
        figures[label]["step_all_s"] = steps[label]
        figures[label]["step_cpu_s"] = min(cpu[label])
    base = figures["unrolled"]
    for label, f in figures.items():
        if label != "unrolled":
            f["compile_speedup"] = base["compile_s"] / f["compile_s"]
            f["lower_compile_speedup"] = (base["lower_s"] + base["compile_s"]) / (
                f["lower_s"] + f["compile_s"]
            )
            f["step_ratio"] = f["step_s"] / base["step_s"]
            f["step_cpu_ratio"] = f["step_cpu_s"] / base["step_cpu_s"]


def _tower_configs(presets, small: bool, layers):
    """(label, ClipConfig) per preset, and per depth of `layers` (None: the preset's)."""
    import slapjax.clip as clip

    for name in presets:
        config = clip.preset(name)
        config = _small(config) if small else config
        for depth in layers or [None]:
            if depth is None:
                yield name, config
            else:
                vision = dataclasses.replace(config.vision, num_hidden_layers=depth)
                yield f"{name}@{depth}", config.replace(vision=vision)


def run(
    presets,
    batch: int,
    repeats: int,
    compile_repeats: int,
    remats,
    small: bool,
    seed: int = 0,
    layers=None,
) -> dict:
    import jax
    import numpy as np

    import slapjax.clip as clip

    results = {}
    for name, config in _tower_configs(presets, small, layers):
        params = jax.tree.map(jax.numpy.asarray, _vision_params(config, seed))
        stacked = clip.stack_layers(params, config)
        size = config.vision.image_size
        pixels = np.random.default_rng(seed).normal(size=(batch, size, size, 3))
        pixels = jax.numpy.asarray(pixels.astype(np.float32))
        variants = {"unrolled": (config, params)}
        for remat in remats:
            variants[variant_label(remat)] = (
                config.replace(scan_layers=True, remat=remat),
                stacked,
            )
        figures, executables = {}, {}
        for label, (variant_config, variant_params) in variants.items():
            print(f"{name}: compiling {label} ...", flush=True)
            figures[label], executables[label] = _variant(
                variant_config, variant_params, pixels, compile_repeats
            )
            # One call before timing: first-run allocations are not the step's cost.
            jax.block_until_ready(executables[label](variant_params, pixels))
            print(f"{name}: {label} compiled in {figures[label]['compile_s']:.1f} s", flush=True)
        run_one = lambda f, *args: jax.block_until_ready(f(*args))  # noqa: E731
        calls = {
            label: functools.partial(run_one, executables[label], p, pixels)
            for label, (_, p) in variants.items()
        }
        _ratios(figures, *common.interleaved(calls, repeats))
        results[name] = _entry("tower", config, figures)
        del executables, calls
    return results


def _table(results: dict) -> str:
    lines = [
        f"{'tower':11} {'variant':20} {'lower s':>7} {'compile s':>9} {'step ms':>8} "
        f"{'cpu ms':>8} {'temp MB':>7} {'compile x':>9} {'lower+c x':>9} {'step':>6} "
        f"{'cpu':>6}"
    ]
    for name, r in results.items():
        for label, f in r["variants"].items():
            temp = f"{f['temp_bytes'] / 2**20:7.0f}" if f["temp_bytes"] is not None else " " * 7
            if "step_ratio" in f:
                ratios = (
                    f"{f['compile_speedup']:9.2f} {f['lower_compile_speedup']:9.2f} "
                    f"{f['step_ratio']:6.3f} {f['step_cpu_ratio']:6.3f}"
                )
            else:
                ratios = ""
            lines.append(
                f"{name:11} {label:20} {f['lower_s']:7.1f} {f['compile_s']:9.1f} "
                f"{f['step_s'] * 1e3:8.0f} {f['step_cpu_s'] * 1e3:8.0f} {temp} {ratios}"
            )
    return "\n".join(lines)


def run_report(
    *,
    presets=("vit_b32", "vit_l14"),
    programs=("tower",),
    batch: int | None = None,
    repeats: int = 3,
    compile_repeats: int = 2,
    remat=("none",),
    small: bool = False,
    layers=None,
    dtype: str = "float32",
) -> dict:
    """Every program's figures with the run's setting and machine: what `markdown` shows."""
    import jax

    batch = batch or (1 if small else 2)
    load_before = common.loadavg()
    start = time.perf_counter()
    results = {}
    for program in programs:
        if program == "tower":
            results[program] = run(
                presets, batch, repeats, compile_repeats, remat, small, layers=layers
            )
        else:
            results[program] = run_train(
                presets, batch, repeats, compile_repeats, remat, dtype=dtype
            )
    return {
        "batch": batch,
        "repeats": repeats,
        "compile_repeats": compile_repeats,
        "dtype": dtype,
        "small": small,
        "device": str(jax.devices()[0]),
        "cpus": os.cpu_count(),
        "machine": common.machine(),
        "loadavg_before": load_before,
        "loadavg_after": common.loadavg(),
        "wall_s": time.perf_counter() - start,
        "programs": results,
    }


def markdown(report: dict) -> str:
    what = {"tower": "E_V forward+backward", "train": "the train step (E_V trained)"}
    lines = []
    for program, results in report["programs"].items():
        lines += [
            f"{what[program]}, batch {report['batch']}, fastest of {report['repeats']} steps, "
            f"on {report['device']} ({report['cpus']} CPUs, load "
            f"{' '.join(report['loadavg_before'])} -> {' '.join(report['loadavg_after'])})"
            f"{' [--small]' if report['small'] else ''}",
            "",
            "```",
            _table(results),
            "```",
            "",
        ]
    lines.append(
        "compile x, lower+c x: unrolled time / this variant's (compile alone, lower+compile); "
        "step, cpu: this variant's step / unrolled step (wall, process CPU)"
    )
    return "\n".join(lines) + "\n"


def figures(report: dict) -> dict:
    out = {}
    for program, results in report["programs"].items():
        for name, r in results.items():
            for label, f in r["variants"].items():
                if "step_ratio" in f:
                    out[f"{program} {name} {label}: compile x"] = f["compile_speedup"]
                    out[f"{program} {name} {label}: step ratio"] = f["step_ratio"]
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["vit_b32", "vit_l14"])
    parser.add_argument("--batch", type=int, default=None, help="default 2 (1 with --small)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compile-repeats", type=int, default=2)
    parser.add_argument(
        "--remat", nargs="+", default=["none"], choices=["none", "full", "dots"],
        help="remat policies of the scanned variants",
    )  # fmt: skip
    parser.add_argument("--small", action="store_true", help="shrunk width, same depth (tower)")
    parser.add_argument(
        "--program", nargs="+", default=["tower"], choices=["tower", "train"],
        help="tower: E_V forward+backward; train: the trainer's whole update (E_V trained)",
    )  # fmt: skip
    parser.add_argument(
        "--layers", nargs="+", type=int, default=None,
        help="tower program at these depths instead of the presets' (compile time vs depth)",
    )  # fmt: skip
    parser.add_argument(
        "--dtype", default="float32", choices=["float32", "bfloat16", "auto"],
        help="model.dtype of the train program (bfloat16 is what an accelerator trains in)",
    )  # fmt: skip
    parser.add_argument("--out", default="runs/benchmarks/compile_scan.json")
    args = parser.parse_args(argv)
    if args.small and "train" in args.program:
        parser.error("--small shrinks the tower program only; the train step is the preset's")
    report = run_report(
        presets=args.presets, programs=args.program, batch=args.batch, repeats=args.repeats,
        compile_repeats=args.compile_repeats, remat=args.remat, small=args.small,
        layers=args.layers, dtype=args.dtype,
    )  # fmt: skip
    print(markdown(report))
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write_text(out, json.dumps(report, indent=2) + "\n")
    print(f"wrote {out} ({report['wall_s']:.0f} s)")
    return report


if __name__ == "__main__":
    main()
