"""Where the train step's compile time goes, unrolled against scanned towers, on XLA:CPU.

    .venv/bin/python -m benchmarks.compile_breakdown [--presets vit_b32 vit_l14_336]
        [--remat none] [--out runs/benchmarks/compile_breakdown.json]

For each preset and variant, a fresh process lowers and compiles the trainer's update (the
program of `benchmarks.compile_scan --program train`, batch 2) with XLA's own timers switched
on (`TF_CPP_VMODULE=cpu_compiler=1,thunk_emitter=1`), and this script reads from its log:

* lower: tracing and lowering to StableHLO (timed in the child);
* HLO passes: XLA's optimisation pipeline over the whole module, which grows with the
  program's size, i.e. with depth when every layer is its own copy;
* codegen: the rest of `compile()`, emitting and JIT-compiling one LLVM kernel per distinct
  fusion. XLA:CPU reuses a kernel for every fusion identical to one already emitted ("Reusing
  kernel" in its log), so 24 unrolled layers cost about as much code generation as one;
* the number of fusions, of distinct kernels, and of reused ones.

The split says which part of the compile time a scanned tower can save on this backend. The
child's compile time is one run (no repeats), on whatever load the machine has.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess
import sys

from benchmarks import common, compile_scan
from slapjax import files

VMODULE = "cpu_compiler=1,thunk_emitter=1"
_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}


def _seconds(text: str) -> float:
    value, unit = text.split()
    return float(value) * _UNITS[unit]


def parse_log(log: str, module: str = "jit_update") -> dict:
    """XLA's timers for `module` from a TF_CPP_VMODULE log: HLO passes, whole compile, kernels."""
    name = re.escape(module)
    passes = re.findall(rf"Running HLO passes on \[{name}\] for CPU time: ([\d.]+ \w+)", log)
    total = re.findall(rf"Compiling \[{name}\] for CPU using JIT time: ([\d.]+ \w+)", log)
    if not passes or not total:
        raise ValueError(f"no XLA:CPU timers for [{module}] in the log (is the backend CPU?)")
    hlo, whole = _seconds(passes[-1]), _seconds(total[-1])
    return {
        "hlo_passes_s": hlo,
        "codegen_s": whole,  # XLA's "JIT time" starts when the HLO passes end
        "kernels_reused": log.count("Reusing kernel"),
        "kernels_compiled": len(re.findall(r"Running LLVM verifier", log)),
    }


def _child(preset: str, remat: str | None) -> dict:
    """In the child process: lower and compile the update; return lower/compile times, fusions."""
    import jax

    from benchmarks import model_scale

    overrides = ["model.dtype=float32"]
    if remat is not None:
        overrides += ["model.scan_layers=True", f"model.remat={remat}"]
    _, clip_config, state, update = model_scale.setup(preset, overrides)
    shapes = model_scale.batch_shapes(clip_config, 2)
    with common.timer() as lower:
        lowered = jax.jit(update, donate_argnums=(0,)).lower(state, shapes, jax.random.key(0))
    with common.timer() as compile_time:
        compiled = lowered.compile()
    return {
        "lower_s": lower.s,
        "compile_s": compile_time.s,
        "fusions": len(re.findall(r" fusion\(", compiled.as_text())),
    }


def measure(preset: str, remat: str | None) -> dict:
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="0", TF_CPP_VMODULE=VMODULE)
    env["JAX_PLATFORMS"] = env.get("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, "-m", "benchmarks.compile_breakdown", "--child", preset]
    cmd += [remat or "unrolled"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    figures.update(parse_log(done.stderr))
    return figures


def _table(results: dict) -> str:
    head = (
        f"{'preset':11} {'variant':19} {'lower s':>7} {'passes s':>8} {'codegen s':>9} "
        f"{'compile s':>9} {'fusions':>7} {'kernels':>7} {'reused':>6}"
    )
    lines = [head]
    for preset, variants in results.items():
        for label, f in variants.items():
            lines.append(
                f"{preset:11} {label:19} {f['lower_s']:7.2f} {f['hlo_passes_s']:8.2f} "
                f"{f['codegen_s']:9.2f} {f['compile_s']:9.2f} {f['fusions']:7d} "
                f"{f['kernels_compiled']:7d} {f['kernels_reused']:6d}"
            )
    return "\n".join(lines)


def run_report(*, presets=("vit_b32", "vit_l14_336"), remat=("none",)) -> dict:
    """{"presets": {preset: {variant: figures}}, "loadavg", "machine"}, each variant measured
    in its own process."""
    results = {}
    for preset in presets:
        results[preset] = {"unrolled": measure(preset, None)}
        for r in remat:
            results[preset][compile_scan.variant_label(r)] = measure(preset, r)
        print(f"{preset}: measured", flush=True)
    return {"loadavg": common.loadavg(), "machine": common.machine(), "presets": results}


def markdown(report: dict) -> str:
    return (
        f"```\n{_table(report['presets'])}\n```\n\n"
        "passes: XLA's HLO optimisation; codegen: the rest of compile (kernel emission and "
        "LLVM); kernels: distinct kernels compiled; reused: fusions served by an identical one\n"
    )


def figures(report: dict) -> dict:
    return {
        f"{preset} {label}: compile s": f["compile_s"]
        for preset, variants in report["presets"].items()
        for label, f in variants.items()
    }


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        preset, variant = argv[1:3]
        print(json.dumps(_child(preset, None if variant == "unrolled" else variant)))
        return {}
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["vit_b32", "vit_l14_336"])
    parser.add_argument(
        "--remat", nargs="+", default=["none"], choices=["none", "full", "dots"],
        help="remat policies of the scanned variants",
    )  # fmt: skip
    parser.add_argument("--out", default="runs/benchmarks/compile_breakdown.json")
    args = parser.parse_args(argv)
    results = run_report(presets=args.presets, remat=args.remat)
    print(markdown(results))
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write_text(out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    main()
