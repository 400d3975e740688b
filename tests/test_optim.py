"""The fused AdamW against the optax chain it replaces (the reference)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from slapjax import config as config_lib
from slapjax import optim, train_step


def _params(rng):
    return {
        "clip": {"w": rng.normal(size=(6, 5)), "b": rng.normal(size=(5,))},
        "head": {"dense": {"kernel": rng.normal(size=(5, 3)), "bias": rng.normal(size=(3,))}},
    }


def _reference(config, total_steps, params):
    """The trainer's optimizer as it was written with optax: clip, then AdamW per label."""
    o = config.optim
    warmup = int(o.warmup_fraction * total_steps)

    def schedule(mult):
        return optax.warmup_cosine_decay_schedule(0.0, o.lr * mult, warmup, total_steps)

    labels = {k: jax.tree.map(lambda _, k=k: k, v) for k, v in params.items()}
    decay = jax.tree.map(lambda v: v.ndim >= 2, params)
    adamw = lambda m: optax.adamw(
        schedule(m), b1=o.b1, b2=o.b2, weight_decay=o.weight_decay, mask=decay
    )
    return optax.chain(
        optax.clip_by_global_norm(o.grad_clip),
        optax.multi_transform({"clip": adamw(o.vision_lr_mult), "head": adamw(1.0)}, labels),
    )


@pytest.mark.parametrize("grad_scale", [1e-3, 10.0])  # below and above the clip norm
def test_trainer_optimizer_matches_optax_chain(grad_scale):
    config = config_lib.load_experiment(
        "base",
        None,
        [
            "optim.lr=0.01",
            "optim.vision_lr_mult=0.1",
            "optim.weight_decay=0.05",
            "optim.grad_clip=1.0",
        ],
    )
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _params(rng))
    mask = {k: True for k in train_step.flatten(params)}
    ours, ref = train_step.make_optimizer(config, 20, mask, params), _reference(config, 20, params)
    p_ours, p_ref = params, params
    s_ours, s_ref = ours.init(params), ref.init(params)
    moved = 0.0
    for step in range(8):
        g = jax.tree.map(
            lambda x: jnp.asarray(rng.normal(size=x.shape) * grad_scale, jnp.float32), params
        )
        u, s_ours = jax.jit(ours.update)(g, s_ours, p_ours)
        p_ours = optax.apply_updates(p_ours, u)
        u, s_ref = ref.update(g, s_ref, p_ref)
        p_ref = optax.apply_updates(p_ref, u)
        for a, b in zip(jax.tree.leaves(p_ours), jax.tree.leaves(p_ref), strict=True):
            np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-7, err_msg=f"step {step}")
    for a, b in zip(jax.tree.leaves(p_ours), jax.tree.leaves(params), strict=True):
        moved = max(moved, float(jnp.abs(a - b).max()))
    assert moved > 1e-3  # the comparison is not between two parameter trees that never moved


def test_per_leaf_rates_and_decay():
    """A zero multiplier freezes a leaf; weight decay only where `decay` says."""
    params = {"a": jnp.ones((2, 2)), "b": jnp.ones((2, 2))}
    zero = jax.tree.map(jnp.zeros_like, params)
    opt = optim.fused_adamw(
        0.1, lr_mult={"a": 0.0, "b": 1.0}, weight_decay=0.5, decay={"a": True, "b": True}
    )
    u, _ = opt.update(zero, opt.init(params), params)
    np.testing.assert_array_equal(u["a"], 0.0)
    np.testing.assert_allclose(u["b"], -0.1 * 0.5)  # zero gradient: decay only
    opt = optim.fused_adamw(0.1, weight_decay=0.5, decay={"a": False, "b": True})
    u, _ = opt.update(zero, opt.init(params), params)
    np.testing.assert_array_equal(u["a"], 0.0)


def test_update_needs_params():
    opt = optim.fused_adamw(0.1)
    params = {"a": jnp.ones(3)}
    with pytest.raises(ValueError, match="parameters"):
        opt.update(params, opt.init(params))
