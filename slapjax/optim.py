"""AdamW with global-norm clipping written as one expression per parameter.

The trainer's optimizer is what `optax.chain(optax.clip_by_global_norm(c),
optax.multi_transform({label: optax.adamw(mult * schedule, mask=decay)}, labels))` computes,
but written as a single function per parameter: clip scale, both moments, bias correction,
decoupled weight decay and the learning rate in one expression. XLA then emits three loops
per parameter (new mu, new nu, and the new parameter reading both) and nothing in between,
where the optax chain also materialised the clipped gradients and the update tree (PyTorch's
fused AdamW is one loop: it stays about 20% faster). On the 88.9M parameters of
ViT-B/32 that is 1.9-2.3x less time in the update on a 2-core CPU
(`python -m benchmarks.optimizer`), where the update was a fifth of the whole train step.

Per-parameter learning-rate multipliers and weight-decay flags are static (Python values in
a tree shaped like the parameters); the schedule is one function of the step count, scaled
by each parameter's multiplier (every schedule the trainer builds is linear in its peak).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax


class AdamWState(NamedTuple):
    count: jax.Array  # int32 scalar: updates applied so far
    mu: Any  # first moments, shaped like the parameters
    nu: Any  # second moments


def fused_adamw(
    schedule: Callable[[jax.Array], jax.Array] | float,
    *,
    lr_mult: Any = 1.0,
    weight_decay: float = 0.0,
    decay: Any = True,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    grad_clip: float = 0.0,
) -> optax.GradientTransformation:
    """AdamW (optax's conventions) fused with clipping; returns updates for `apply_updates`.

    schedule: learning rate as a function of the update count (optax convention: the first
      update uses schedule(0)), or a constant.
    lr_mult: a float, or a tree of floats matching the parameters (a leaf's rate is
      lr_mult * schedule(count)).
    decay: a bool, or a tree of bools matching the parameters: which get weight decay.
    grad_clip: if > 0, gradients are scaled by min(1, grad_clip / global_norm) first.
    """

    def init(params):
        zeros = lambda: jax.tree.map(jnp.zeros_like, params)  # two trees: both get donated
        return AdamWState(jnp.zeros((), jnp.int32), zeros(), zeros())

    def update(grads, state: AdamWState, params=None):
        if params is None:
            raise ValueError(
                "fused_adamw needs the parameters (weight decay): update(g, s, params)"
            )
        lr = schedule(state.count) if callable(schedule) else jnp.asarray(schedule)
        if grad_clip > 0:
            norm = optax.global_norm(grads)
            scale = jnp.where(norm < grad_clip, 1.0, grad_clip / norm)
        else:
            scale = 1.0
        count = state.count + 1
        t = count.astype(jnp.float32)
        correct1, correct2 = 1.0 - b1**t, 1.0 - b2**t
        treedef = jax.tree.structure(params)
        mults = _broadcast(lr_mult, treedef)
        decays = _broadcast(decay, treedef)

        def leaf(g, mu, nu, p, mult, decayed):
            g = g * scale
            mu = b1 * mu + (1.0 - b1) * g
            nu = b2 * nu + (1.0 - b2) * (g * g)
            step = (mu / correct1) / (jnp.sqrt(nu / correct2) + eps)
            if decayed and weight_decay:
                step = step + weight_decay * p
            return (-(lr * mult) * step).astype(p.dtype), mu, nu

        leaves = [
            leaf(*args)
            for args in zip(
                treedef.flatten_up_to(grads),
                treedef.flatten_up_to(state.mu),
                treedef.flatten_up_to(state.nu),
                treedef.flatten_up_to(params),
                mults,
                decays,
                strict=True,
            )
        ]
        updates, mu, nu = (treedef.unflatten([x[i] for x in leaves]) for i in range(3))
        return updates, AdamWState(count, mu, nu)

    return optax.GradientTransformation(init, update)


def _broadcast(value, treedef) -> list:
    """A scalar for every leaf, or the leaves of a tree with `treedef`'s structure."""
    if isinstance(value, (bool, int, float)):
        return [value] * treedef.num_leaves
    return treedef.flatten_up_to(value)
