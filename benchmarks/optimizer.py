"""The optimizer update alone: the fused AdamW against the optax chain and PyTorch's AdamW.

    .venv/bin/python -m benchmarks.optimizer [--recipe vit_b32] [--repeats 9]

One update (global-norm clipping, AdamW with per-group learning rates and weight decay on
matrices) over the recipe's trainable parameters (88.9M for ViT-B/32 with its head), with
the same random gradients, timed round-robin, fastest of `--repeats`:

- `slapjax.optim.fused_adamw` as the trainer builds it (`train_step.make_optimizer`), jitted with
  parameters and state donated;
- the optax chain it replaced, `chain(clip_by_global_norm, multi_transform({label:
  adamw(...)}))`, jitted and donated the same way;
- `torch.optim.AdamW` (default multi-tensor "foreach", and `fused=True`) after
  `clip_grad_norm_`.

The update is memory-bound: the figure next to each time is the bandwidth it would take to
move the 7 arrays an ideal single pass touches (read param, grad, mu, nu; write param, mu, nu).
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks import common
from benchmarks import train_step as ts
from slapjax import train_step


def optax_chain(config, params):
    """The trainer's optimizer as it was written with optax before `slapjax.optim`."""
    o = config.optim
    labels = {k: jax.tree.map(lambda _, k=k: k, v) for k, v in params.items()}
    decay = jax.tree.map(lambda v: np.ndim(v) >= 2, params)

    def adamw(mult):
        return optax.adamw(o.lr * mult, b1=o.b1, b2=o.b2, weight_decay=o.weight_decay, mask=decay)

    return optax.chain(
        optax.clip_by_global_norm(o.grad_clip),
        optax.multi_transform({"clip": adamw(o.vision_lr_mult), "head": adamw(1.0)}, labels),
    )


def run(recipe: str = "vit_b32", *, repeats: int = 9) -> dict:
    import torch

    torch.set_num_threads(os.cpu_count())
    setup = ts.make_setup(recipe)
    config = setup.config
    mask = train_step.trainable_mask(setup.params, train_step.effective_rules(config))
    trainable, _ = train_step.split_params(setup.params, mask)
    params = jax.tree.map(jnp.asarray, trainable)
    rng = np.random.default_rng(0)
    grads = jax.tree.map(
        lambda p: jnp.asarray(rng.normal(size=p.shape).astype(np.float32) * 1e-3), params
    )
    size = sum(int(np.size(x)) for x in jax.tree.leaves(params))

    def jax_runner(optimizer):
        def step(p, s, g):
            updates, s = optimizer.update(g, s, p)
            return optax.apply_updates(p, updates), s

        fn = jax.jit(step, donate_argnums=(0, 1))
        box = [jax.tree.map(jnp.copy, params), optimizer.init(params)]

        def call():
            box[0], box[1] = jax.block_until_ready(fn(box[0], box[1], grads))

        call()
        return call

    o = config.optim

    def torch_runner(fused: bool):
        tensors = [torch.from_numpy(np.array(x)) for x in jax.tree.leaves(params)]
        tparams = [torch.nn.Parameter(t) for t in tensors]
        for q, g in zip(tparams, jax.tree.leaves(grads), strict=True):
            q.grad = torch.from_numpy(np.array(g))
        groups = [
            {"params": [q for q in tparams if q.ndim >= 2], "weight_decay": o.weight_decay},
            {"params": [q for q in tparams if q.ndim < 2], "weight_decay": 0.0},
        ]
        opt = torch.optim.AdamW(groups, lr=o.lr, betas=(o.b1, o.b2), eps=1e-8, fused=fused)

        def call():
            torch.nn.utils.clip_grad_norm_(tparams, o.grad_clip)
            opt.step()

        call()
        return call

    fns = {
        "fused (slapjax.optim)": jax_runner(
            train_step.make_optimizer(config, 1000, mask, setup.params)
        ),
        "optax chain": jax_runner(optax_chain(config, params)),
        "PyTorch AdamW foreach": torch_runner(False),
        "PyTorch AdamW fused": torch_runner(True),
    }
    return {
        "recipe": recipe,
        "params": size,
        "repeats": repeats,
        "times": ts.interleaved_times(fns, repeats),
    }


def report(r: dict) -> list[str]:
    bytes_ideal = 7 * 4 * r["params"]
    lines = [
        f"{r['recipe']}: one AdamW update with clipping over {r['params'] / 1e6:.1f}M "
        f"parameters, fastest of {r['repeats']}"
    ]
    fused = r["times"]["fused (slapjax.optim)"]
    for name, t in r["times"].items():
        lines.append(
            f"  {name:24s} {t * 1e3:8.1f} ms  {bytes_ideal / t / 1e9:5.1f} GB/s at one pass  "
            f"{t / fused:5.2f}x the fused"
        )
    return lines


def markdown(r: dict) -> str:
    lines = ["| update | time | GB/s at one pass | x the fused |", "|---|---|---|---|"]
    fused = r["times"]["fused (slapjax.optim)"]
    for name, t in r["times"].items():
        lines.append(
            f"| {name} | {t * 1e3:.1f} ms | {7 * 4 * r['params'] / t / 1e9:.1f} | {t / fused:.2f} |"
        )
    lines += [
        "",
        f"`python -m benchmarks.optimizer --recipe {r['recipe']}`: clipping plus AdamW over "
        f"{r['params'] / 1e6:.1f}M parameters with the same gradients, fastest of "
        f"{r['repeats']}; one pass = reading param, grad and both moments and writing param "
        "and moments once.",
    ]
    return "\n".join(lines) + "\n"


def figures(r: dict) -> dict:
    fused = r["times"]["fused (slapjax.optim)"]
    return {f"{name} / fused": t / fused for name, t in r["times"].items()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", default="vit_b32", choices=ts.RECIPES)
    parser.add_argument("--repeats", type=int, default=9)
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    r = run(args.recipe, repeats=args.repeats)
    print("\n".join(report(r)), flush=True)
    return common.finish(args, "optimizer", r, markdown(r))


if __name__ == "__main__":
    main()
