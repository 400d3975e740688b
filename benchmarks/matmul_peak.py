"""This machine's measured matrix-multiply peak: a big float32 (and bfloat16) matmul.

    .venv/bin/python -m benchmarks.matmul_peak [--n 2048] [--repeats 5]

The train step's achieved FLOP/s is compared with this number, measured in the same run,
because on a shared CPU the physical limit is whatever the cores deliver right now. JAX runs
the product through XLA's CPU dot (Eigen or oneDNN, by XLA_FLAGS); numpy through its BLAS
(OpenBLAS in the wheels). FLOPs of an n x n by n x n product: 2 n^3.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common


def _best(fn, repeats: int) -> float:
    # The fastest repeat: the peak is what the machine can do, not what the load left.
    times = common.wall_times(fn, repeats)
    return min(times), statistics.median(times)


def run(n: int = 2048, repeats: int = 5, dtypes=("float32", "bfloat16")) -> dict:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(n, n)).astype(np.float32)
    b = rng.normal(size=(n, n)).astype(np.float32)
    flops = 2.0 * n**3
    out = {"n": n, "repeats": repeats}
    matmul = jax.jit(jnp.matmul)
    for dtype in dtypes:
        x, y = jnp.asarray(a, dtype), jnp.asarray(b, dtype)
        jax.block_until_ready(matmul(x, y))
        best, median = _best(lambda x=x, y=y: jax.block_until_ready(matmul(x, y)), repeats)
        out[f"jax_{dtype}"] = flops / best
        out[f"jax_{dtype}_median"] = flops / median
    np.matmul(a, b)
    best, median = _best(lambda: np.matmul(a, b), repeats)
    out["numpy_float32"] = flops / best
    out["numpy_float32_median"] = flops / median
    return out


def markdown(r: dict) -> str:
    lines = [
        f"matmul {r['n']}x{r['n']}, fastest (median) of {r['repeats']}, GFLOP/s:",
        "",
        "| product | GFLOP/s |",
        "|---|---|",
    ]
    for key in ("jax_float32", "jax_bfloat16", "numpy_float32"):
        if key in r:
            lines.append(f"| {key} | {r[key] / 1e9:.1f} ({r[key + '_median'] / 1e9:.1f}) |")
    return "\n".join(lines) + "\n"


def figures(r: dict) -> dict:
    return {f"{k} GFLOP/s": r[k] / 1e9 for k in ("jax_float32", "jax_bfloat16", "numpy_float32")}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=5)
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    r = run(args.n, args.repeats)
    text = markdown(r)
    print(text)
    return common.finish(args, "matmul_peak", r, text)


if __name__ == "__main__":
    main()
