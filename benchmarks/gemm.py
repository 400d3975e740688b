"""The train step's matrix multiplies alone: JAX (XLA's CPU dot) against PyTorch (MKL).

    .venv/bin/python -m benchmarks.gemm [--recipe vit_b32 synthetic] [--batch 8] [--repeats 15]

For each recipe's vision transformer, the float32 matmuls one encoder layer runs in a train
step, at the step's sizes (M = images x tokens rows): the forward product x @ W, the data
gradient dy @ W^T and the weight gradient x^T @ dy, for the attention projections (width x
width) and the MLP (width x 4 width and back). Each is jitted on its own in JAX and called
as `torch.matmul` (with the transposes as views, which MKL takes without copying); the two
are timed round-robin and the fastest of `--repeats` kept. The figure is GFLOP/s and the
JAX/PyTorch time ratio: the kernels' share of the whole-step ratio of
`benchmarks/torch_step.py`.
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks import train_step as ts


def layer_matmuls(recipe: str, batch: int) -> list[dict]:
    """(name, pass, m, k, n, layout, count per layer) of one encoder layer's matmuls."""
    config = ts.recipe_config(recipe)
    clip_config, _ = ts.recipe_clip_config(recipe, config)
    v = clip_config.vision
    rows = batch * v.num_positions
    width, hidden = v.hidden_size, v.intermediate_size
    out = []
    # (name, k, n, how many per layer): q, k, v and out projections; the MLP's two.
    shapes = (
        ("attention projection", width, width, 4),
        ("mlp fc1", width, hidden, 1),
        ("mlp fc2", hidden, width, 1),
    )
    for name, k, n, count in shapes:
        out += [
            {"name": name, "pass": "forward x @ W", "m": rows, "k": k, "n": n, "layout": "nn"},
            {"name": name, "pass": "data grad dy @ W^T", "m": rows, "k": n, "n": k, "layout": "nt"},
            {"name": name, "pass": "weight grad x^T @ dy", "m": k, "k": rows, "n": n,
             "layout": "tn"},
        ]  # fmt: skip
        for row in out[-3:]:
            row["count"] = count
    return out


def _operands(shape: dict, rng):
    m, k, n, layout = shape["m"], shape["k"], shape["n"], shape["layout"]
    a = rng.standard_normal((k, m) if layout == "tn" else (m, k), dtype=np.float32)
    b = rng.standard_normal((n, k) if layout == "nt" else (k, n), dtype=np.float32)
    return a, b


def _product(layout: str):
    if layout == "nn":
        return lambda a, b: a @ b
    if layout == "nt":
        return lambda a, b: a @ b.T
    return lambda a, b: a.T @ b


def run(recipe: str, *, batch: int | None = None, repeats: int = 15) -> dict:
    import torch

    torch.set_num_threads(os.cpu_count())
    batch = batch or ts.DEFAULT_BATCH[recipe]
    rng = np.random.default_rng(0)
    rows = []
    for shape in layer_matmuls(recipe, batch):
        a, b = _operands(shape, rng)
        product = _product(shape["layout"])
        jax_fn = jax.jit(product)
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        np.testing.assert_allclose(
            np.asarray(jax_fn(ja, jb)), product(ta, tb).numpy(), rtol=1e-3, atol=1e-2
        )
        t = ts.interleaved_times(
            {
                "jax": lambda f=jax_fn, x=ja, y=jb: jax.block_until_ready(f(x, y)),
                "torch": lambda f=product, x=ta, y=tb: f(x, y),
            },
            repeats,
        )
        flops = 2.0 * shape["m"] * shape["k"] * shape["n"]
        rows.append({**shape, "flops": flops, "jax_s": t["jax"], "torch_s": t["torch"]})
    jax_total = sum(r["count"] * r["jax_s"] for r in rows)
    torch_total = sum(r["count"] * r["torch_s"] for r in rows)
    return {
        "recipe": recipe,
        "batch": batch,
        "repeats": repeats,
        "rows": rows,
        "jax_s": jax_total,
        "torch_s": torch_total,
    }


def report(r: dict) -> list[str]:
    lines = [
        f"{r['recipe']}: one encoder layer's float32 matmuls at batch {r['batch']}, "
        f"fastest of {r['repeats']}",
        f"  {'matmul':22s} {'pass':22s} {'m x k x n':>18s} {'JAX GFLOP/s':>12s} "
        f"{'PyTorch':>8s} {'JAX/PyTorch':>12s}",
    ]
    for row in r["rows"]:
        dims = f"{row['m']}x{row['k']}x{row['n']}"
        lines.append(
            f"  {row['name']:22s} {row['pass']:22s} {dims:>18s} "
            f"{row['flops'] / row['jax_s'] / 1e9:12.1f} {row['flops'] / row['torch_s'] / 1e9:8.1f} "
            f"{row['jax_s'] / row['torch_s']:12.2f}"
        )
    lines.append(
        f"  one layer (attention projections x4): JAX {r['jax_s'] * 1e3:.1f} ms, "
        f"PyTorch {r['torch_s'] * 1e3:.1f} ms: JAX/PyTorch {r['jax_s'] / r['torch_s']:.2f}"
    )
    return lines


def run_recipes(recipes=("vit_b32", "synthetic"), *, batches=None, repeats: int = 15) -> dict:
    """{"recipes": [run(recipe) for each]}: the form `benchmarks.run_all` reports."""
    batches = batches or {}
    return {"recipes": [run(r, batch=batches.get(r), repeats=repeats) for r in recipes]}


def markdown(result: dict) -> str:
    lines = [
        "| recipe | matmul | pass | m x k x n | JAX GFLOP/s | PyTorch GFLOP/s | JAX / PyTorch |",
        "|---|---|---|---|---|---|---|",
    ]
    for g in result["recipes"]:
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
    return "\n".join(lines) + "\n"


def figures(result: dict) -> dict:
    return {
        f"{g['recipe']}: layer JAX / PyTorch": g["jax_s"] / g["torch_s"] for g in result["recipes"]
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=list(ts.RECIPES[:2]), choices=ts.RECIPES)
    parser.add_argument("--batch", type=int, default=None, help="images per step")
    parser.add_argument("--repeats", type=int, default=15)
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    batches = dict.fromkeys(args.recipe, args.batch) if args.batch else None
    result = run_recipes(args.recipe, batches=batches, repeats=args.repeats)
    for r in result["recipes"]:
        print("\n".join(report(r)), flush=True)
    return common.finish(args, "gemm", result, markdown(result))


if __name__ == "__main__":
    main()
