"""Model scale on fake CPU devices: per-device memory of the ViT-L/14 step, bf16 step time.

    .venv/bin/python -m benchmarks.model_scale [--preset vit_l14_336] [--skip-time]

On fewer than 8 devices it runs itself again on 8 fake CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=8).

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

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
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
    box = [random_state(state, r)]
    b = random_batch(clip_config, batch, r)
    fn = jax.jit(update)
    rng = jax.random.key(0)

    def step():
        box[0], m = fn(box[0], b, rng)
        jax.block_until_ready(m)

    return common.fastest_time(step, repeats, warmup=1)


def run(
    *,
    preset: str = "vit_l14_336",
    skip_time: bool = False,
    repeats: int = 3,
    time_preset: str = "vit_b32",
    time_batch: int = 4,
) -> dict:
    """Peak bytes per device on each mesh and remat policy; the bf16/f32 step times. Needs 8
    devices: without them it runs itself in a subprocess on 8 fake CPU devices."""
    if jax.device_count() != 8:
        argv = ["benchmarks.model_scale", "--preset", preset, "--repeats", str(repeats)]
        argv += ["--time-preset", time_preset, "--time-batch", str(time_batch), "--out", ""]
        argv += ["--skip-time"] if skip_time else []
        env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=8", "JAX_PLATFORMS": "cpu"}
        return common.over_processes(argv, 1, env=env)[0]
    out = {"preset": preset, "dp_bytes": peak_bytes(preset, (8, 1), "none")}
    out["fsdp_bytes"] = {r: peak_bytes(preset, (1, 8), r) for r in ("none", "full", "dots")}
    if not skip_time:
        with jax.default_device(jax.devices()[0]):
            out["time_preset"], out["time_batch"] = time_preset, time_batch
            out["float32_s"] = step_time(time_preset, "float32", time_batch, repeats)
            out["bfloat16_s"] = step_time(time_preset, "bfloat16", time_batch, repeats)
    return out


def markdown(r: dict) -> str:
    gib = 2**30
    dp = r["dp_bytes"]
    lines = [
        f"{r['preset']} step, peak memory per device of 8: (8, 1) mesh {dp / gib:.2f} GiB",
        "",
        "| mesh (data, fsdp) | remat | GiB per device | x less than (8, 1) |",
        "|---|---|---|---|",
        f"| (8, 1) | none | {dp / gib:.2f} | 1.00 |",
    ]
    for remat, b in r["fsdp_bytes"].items():
        lines.append(f"| (1, 8) | {remat} | {b / gib:.2f} | {dp / b:.2f} |")
    if "float32_s" in r:
        lines += [
            "",
            f"{r['time_preset']} step on this CPU, batch {r['time_batch']}: float32 "
            f"{r['float32_s']:.2f} s, bfloat16 {r['bfloat16_s']:.2f} s "
            f"(bf16/f32 = {r['bfloat16_s'] / r['float32_s']:.2f})",
        ]
    return "\n".join(lines) + "\n"


def figures(r: dict) -> dict:
    out = {f"(1, 8) remat={k}: x less than (8, 1)": r["dp_bytes"] / v
           for k, v in r["fsdp_bytes"].items()}  # fmt: skip
    if "float32_s" in r:
        out["bf16 / f32 step"] = r["bfloat16_s"] / r["float32_s"]
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="vit_l14_336")
    parser.add_argument("--skip-time", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--time-preset", default="vit_b32", help="the bf16/f32 step's preset")
    parser.add_argument("--time-batch", type=int, default=4)
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    r = run(
        preset=args.preset, skip_time=args.skip_time, repeats=args.repeats,
        time_preset=args.time_preset, time_batch=args.time_batch,
    )  # fmt: skip
    text = markdown(r)
    print(text)
    return common.finish(args, "model_scale", r, text)


if __name__ == "__main__":
    main()
