"""Model scale on fake CPU devices: per-device memory of the ViT-L/14 step, bf16 step time.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 \\
        .venv/bin/python -m benchmarks.model_scale [--preset vit_l14_336] [--skip-time]

1. Peak memory per device of the ViT-L/14 (336 px) train step, E_V trained, scanned towers,
   one image per device, from the compiled step's memory analysis (arguments + outputs +
   temporaries - aliased), on the (8, 1) mesh (data parallel) against (1, 8) (fsdp), and on
   (1, 8) for each remat policy. Nothing is allocated: the step is compiled on abstract
   arrays that carry the trainer's shardings (`slapjax.sharding`).
2. bfloat16 against float32 step time of the ViT-B/32 step on this CPU (one device, batch 4);
   the figure that counts is an accelerator's.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from slapjax import clip as clip_lib
from slapjax import config as config_lib
from slapjax import model, sharding, train_step

TASKS, NUM_TASKS, STRINGS = 8, 64, 4


def setup(preset: str, overrides=()):
    config = config_lib.load_experiment(
        "base", None, [f"clip.preset={preset}", "clip.require_init=false", *overrides]
    )
    clip_config = clip_lib.preset(preset).replace(**model.clip_options(config))
    head = model.head_from_config(config)
    d = clip_config.projection_dim
    params = jax.eval_shape(
        lambda r: {
            "clip": clip_lib.init_params(clip_config, r),
            "head": head.init(r, jnp.zeros((1, d)), jnp.zeros((1, 1, d)))["params"],
        },
        jax.random.key(0),
    )
    mask = train_step.trainable_mask(params, train_step.effective_rules(config))
    trained, frozen = train_step.split_params(params, mask)
    optimizer = train_step.make_optimizer(config, 1000, mask, params)
    text = train_step.TextTables(
        jax.ShapeDtypeStruct((NUM_TASKS * STRINGS, d), jnp.float32),
        jax.ShapeDtypeStruct((NUM_TASKS, STRINGS), jnp.int32),
        jax.ShapeDtypeStruct((NUM_TASKS,), jnp.int32),
    )
    state = train_step.TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32),
        params=trained,
        frozen=frozen,
        opt_state=jax.eval_shape(optimizer.init, trained),
        text=text,
    )
    update = train_step.make_update(
        clip_config, head, optimizer, rephrase=True, cached_images=False
    )
    return config, clip_config, state, update


def batch_shapes(clip_config, batch: int) -> dict:
    s = clip_config.vision.image_size
    f = jax.ShapeDtypeStruct
    return {
        "image": f((batch, s, s, 3), jnp.uint8),
        "target_mean": f((batch, TASKS, 3), jnp.float32),
        "target_sigma": f((batch, TASKS), jnp.float32),
        "task_index": f((batch, TASKS), jnp.int32),
        "pair_mask": f((batch, TASKS), jnp.bool_),
    }


def peak_bytes(preset: str, mesh_shape, remat: str) -> int:
    overrides = [f"mesh.data={mesh_shape[0]}", f"mesh.fsdp={mesh_shape[1]}"]
    overrides += ["model.scan_layers=True", f"model.remat={remat}", "model.dtype=float32"]
    config, clip_config, state, update = setup(preset, overrides)
    mesh = sharding.make_mesh(config)
    state_s = sharding.state_shardings(mesh, state, config)
    data_s = sharding.batch_sharding(mesh)
    rep = sharding.replicated(mesh)
    jitted = jax.jit(
        update,
        in_shardings=(state_s, data_s, rep),
        out_shardings=(state_s, rep),
        donate_argnums=(0,),
    )
    rng = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    compiled = jitted.lower(state, batch_shapes(clip_config, mesh.size), rng).compile()
    m = compiled.memory_analysis()
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def random_state(state, r: np.random.Generator) -> train_step.TrainState:
    """Arrays for the abstract `state` of `setup`: small normal weights and moments, step 0,
    a text table of NUM_TASKS tasks with STRINGS strings each. Step times do not depend on the
    values."""

    def fill(x):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.zeros(x.shape, x.dtype)
        return jnp.asarray(r.standard_normal(x.shape, np.float32) * 0.02, x.dtype)

    return jax.tree.map(fill, state).replace(
        step=jnp.zeros((), jnp.int32),
        text=train_step.TextTables(
            jnp.asarray(r.standard_normal(state.text.embeddings.shape, np.float32)),
            jnp.arange(NUM_TASKS * STRINGS, dtype=jnp.int32).reshape(NUM_TASKS, STRINGS),
            jnp.full((NUM_TASKS,), STRINGS, jnp.int32),
        ),
    )


def random_batch(clip_config, batch: int, r: np.random.Generator) -> dict:
    """A host batch of `batch_shapes`: random images and targets, every task slot a pair."""
    s = clip_config.vision.image_size
    return {
        "image": r.integers(0, 256, (batch, s, s, 3), dtype=np.uint8),
        "target_mean": r.normal(size=(batch, TASKS, 3)).astype(np.float32),
        "target_sigma": r.uniform(0.1, 0.5, (batch, TASKS)).astype(np.float32),
        "task_index": r.integers(0, NUM_TASKS, (batch, TASKS)).astype(np.int32),
        "pair_mask": np.ones((batch, TASKS), bool),
    }


def step_time(preset: str, dtype: str, batch: int, repeats: int) -> float:
    config, clip_config, state, update = setup(preset, [f"model.dtype={dtype}"])
    r = np.random.default_rng(0)
    real, b = random_state(state, r), random_batch(clip_config, batch, r)
    fn = jax.jit(update)
    rng = jax.random.key(0)
    real, m = fn(real, b, rng)
    jax.block_until_ready(m)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        real, m = fn(real, b, rng)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="vit_l14_336")
    parser.add_argument("--skip-time", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    n = jax.device_count()
    if n != 8:
        raise SystemExit(f"needs 8 devices (XLA_FLAGS=...device_count=8), found {n}")
    gib = 2**30
    dp = peak_bytes(args.preset, (8, 1), "none")
    print(f"{args.preset} step, per device: (8,1) {dp / gib:.2f} GiB", flush=True)
    fs = {remat: peak_bytes(args.preset, (1, 8), remat) for remat in ("none", "full", "dots")}
    for remat, b in fs.items():
        print(f"  (1,8) remat={remat}: {b / gib:.2f} GiB ({dp / b:.2f}x less than (8,1))")
    if not args.skip_time:
        with jax.default_device(jax.devices()[0]):
            f32 = step_time("vit_b32", "float32", 4, args.repeats)
            bf16 = step_time("vit_b32", "bfloat16", 4, args.repeats)
        print(
            f"vit_b32 step on this CPU: float32 {f32:.2f} s, bfloat16 {bf16:.2f} s "
            f"(bf16/f32 = {bf16 / f32:.2f})"
        )


if __name__ == "__main__":
    main()
