"""The SLAP train step: grouped pairs against one pair per example, cached embeddings, FLOPs.

    .venv/bin/python -m benchmarks.train_step [--recipe vit_b32 synthetic] [--batch 8]
        [--repeats 3] [--dtype float32]

Recipes: `vit_b32` is the paper's (`experiments/base.py`) with a randomly initialised
ViT-B/32 CLIP (`clip.preset=vit_b32`, `clip.require_init=false`); `synthetic` is
`experiments/synthetic.py` with its CLIP architecture (the pretrained synthetic CLIP's
`config.json` when `runs/clip_synthetic/clip` exists, else the `tiny` preset at the recipe's
image size) and random weights. Speed does not depend on the weights.

Printed, each a ratio of times measured in this run:
1. training pairs/s of the grouped batch (B images, each with all its tasks: `T` slots of
   which a varying number are valid) against one pair per example (the same B images, T=1),
   against the ideal, the mean number of valid tasks per image;
2. the text tower's share of the step (its FLOPs in the compiled step, which must be zero
   because text embeddings are gathered from the cache), what it would cost if it ran in the
   step, and with E_V frozen, the step on cached image embeddings against the step that runs
   the frozen tower;
3. (see `benchmarks/torch_step.py`) and 4. the step's FLOP/s from XLA's cost analysis.

The state and the update are built as the trainer builds them (`slapjax.train`): the same
`trainable_mask`, `split_params`, `make_optimizer`, `TrainState`, `make_update`, jitted with the
state replicated and the batch sharded over a 1-D `Mesh(('data',))`, the state donated. Each
jitted step is traced once per batch shape; `StepFn.traces` counts it and the benchmark asserts
it. Text embeddings are random unit vectors (the text tower is never run: the step only
gathers from the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from benchmarks import common
from slapjax import clip as clip_lib
from slapjax import config as config_lib
from slapjax import model, train_step

RECIPES = ("vit_b32", "synthetic", "tiny")
# Task slots per image (T) and default images per step, per recipe. Ego-Exo4D cooking takes
# have roughly 8 to 16 keysteps; the synthetic kitchens 6 to 12 (data_pipeline.synth). `tiny`
# is `experiments/smoke.py` (the `tiny` CLIP at 32 px): what the suite runs every benchmark at.
TASK_SLOTS = {"vit_b32": 12, "synthetic": 10, "tiny": 4}
DEFAULT_BATCH = {"vit_b32": 8, "synthetic": 32, "tiny": 4}
NUM_TASKS = 64  # rows of the cached task table
NUM_REPHRASINGS = 4  # strings per task (the description and three rephrasings)
SYNTHETIC_CLIP = "runs/clip_synthetic/clip/config.json"


def recipe_config(recipe: str, overrides=()):
    """The experiment config of `recipe`, with random CLIP weights allowed.

    A constant learning rate (no warm-up), so that the first update already moves the weights
    and `benchmarks/torch_step.py` can compare the loss after it.
    """
    overrides = ("optim.schedule=constant", "optim.warmup_fraction=0.0", *overrides)
    if recipe == "vit_b32":
        return config_lib.load_experiment(
            "base", None, ["clip.preset=vit_b32", "clip.require_init=false", *overrides]
        )
    if recipe == "synthetic":
        return config_lib.load_experiment(
            "synthetic", None, ["clip.init=", "clip.require_init=false", *overrides]
        )
    if recipe == "tiny":
        return config_lib.load_experiment("smoke", None, list(overrides))
    raise ValueError(f"unknown recipe {recipe!r}; known: {', '.join(RECIPES)}")


def recipe_clip_config(recipe: str, config) -> tuple[clip_lib.ClipConfig, str]:
    """(CLIP architecture, where it came from) for `recipe`."""
    if recipe in ("vit_b32", "tiny"):
        name = "vit_b32" if recipe == "vit_b32" else "tiny"
        return clip_lib.preset(name).replace(dtype=model.compute_dtype(config)), f"preset {name}"
    if os.path.exists(SYNTHETIC_CLIP):
        import json

        with open(SYNTHETIC_CLIP) as f:
            clip_config = clip_lib.ClipConfig.from_hf(json.load(f))
        source = SYNTHETIC_CLIP
    else:
        tiny = clip_lib.preset("tiny")
        clip_config = tiny.replace(
            vision=dataclasses.replace(tiny.vision, image_size=config.data.image_size)
        )
        source = f"preset tiny at {config.data.image_size} px ({SYNTHETIC_CLIP} absent)"
    return clip_config.replace(dtype=model.compute_dtype(config)), source


@dataclasses.dataclass
class Setup:
    """Everything a step needs except the batch: config, model, full params, text tables."""

    recipe: str
    config: Any
    clip_config: clip_lib.ClipConfig
    clip_source: str
    head: model.AffordanceHead
    params: dict  # {"clip": ..., "head": ...}, numpy
    text: train_step.TextTables
    task_slots: int


def make_setup(recipe: str, *, seed: int = 0, overrides=(), dtype: str | None = None) -> Setup:
    if dtype:
        overrides = (*overrides, f"model.dtype={dtype}")
    config = recipe_config(recipe, overrides)
    clip_config, source = recipe_clip_config(recipe, config)
    rng = jax.random.key(seed)
    clip_params = jax.tree.map(np.asarray, clip_lib.init_params(clip_config, rng))
    head = model.head_from_config(config)
    dim = clip_config.projection_dim
    dummy = np.zeros((1, dim), np.float32)
    # Jitted: one compile instead of one per eager op (seconds each on a loaded machine).
    head_params = jax.jit(head.init)(jax.random.fold_in(rng, 2), dummy, dummy[:, None])["params"]
    params = {"clip": clip_params, "head": jax.tree.map(np.asarray, head_params)}
    text = random_text_tables(dim, seed)
    return Setup(recipe, config, clip_config, source, head, params, text, TASK_SLOTS[recipe])


def random_text_tables(dim: int, seed: int = 0) -> train_step.TextTables:
    """A text cache of random unit vectors: NUM_TASKS tasks with 1..NUM_REPHRASINGS strings."""
    r = np.random.default_rng(seed)
    emb = r.normal(size=(NUM_TASKS * NUM_REPHRASINGS, dim)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
    strings = np.arange(NUM_TASKS * NUM_REPHRASINGS, dtype=np.int32).reshape(NUM_TASKS, -1)
    num = r.integers(1, NUM_REPHRASINGS + 1, size=NUM_TASKS).astype(np.int32)
    # numpy, so that each step donating its state gets its own device copy.
    return train_step.TextTables(emb, strings, num)


def make_batches(setup: Setup, batch_size: int, seed: int = 0) -> tuple[dict, dict]:
    """(grouped, naive) device batches over the same images.

    Grouped: T task slots per image, between T/2 and T of them valid (takes differ in their
    number of tasks). Naive: one pair per example, each image with its first task.
    """
    r = np.random.default_rng(seed)
    size = setup.clip_config.vision.image_size
    t = setup.task_slots
    images = r.integers(0, 256, size=(batch_size, size, size, 3), dtype=np.uint8)
    valid = r.integers(t // 2, t + 1, size=batch_size)
    mask = np.arange(t)[None, :] < valid[:, None]
    grouped = {
        "image": images,
        "target_mean": r.normal(size=(batch_size, t, 3)).astype(np.float32),
        "target_sigma": r.uniform(0.05, 0.5, size=(batch_size, t)).astype(np.float32),
        "task_index": np.where(mask, r.integers(0, NUM_TASKS, size=(batch_size, t)), -1).astype(
            np.int32
        ),
        "pair_mask": mask,
    }
    naive = {k: (v if k == "image" else np.ascontiguousarray(v[:, :1])) for k, v in grouped.items()}
    return grouped, naive


class StepFn:
    """The trainer's jitted update, counting its traces (one per batch shape is expected)."""

    def __init__(
        self,
        setup: Setup,
        *,
        train_vision: bool = True,
        cached_images: bool = False,
        rephrase: bool | None = None,
        donate: bool = True,
        mesh: Mesh | None = None,
    ):
        config = setup.config.copy_and_resolve_references()
        config.model.train_vision = train_vision
        mask = train_step.trainable_mask(setup.params, train_step.effective_rules(config))
        train_params, frozen = train_step.split_params(setup.params, mask)
        optimizer = train_step.make_optimizer(config, 1000, mask, setup.params)
        self.mask = mask
        self.state = train_step.TrainState(
            step=jnp.zeros((), jnp.int32),
            params=train_params,
            frozen=frozen,
            opt_state=jax.jit(optimizer.init)(train_params),
            text=setup.text,
        )
        rephrase = config.data.rephrase if rephrase is None else rephrase
        update = train_step.make_update(
            setup.clip_config,
            setup.head,
            optimizer,
            rephrase=rephrase,
            cached_images=cached_images,
        )
        self.traces = 0

        def counted(state, batch, rng):
            self.traces += 1
            return update(state, batch, rng)

        self.mesh = mesh or Mesh(np.asarray(jax.devices()), ("data",))
        self.replicated = NamedSharding(self.mesh, P())
        self.data_sharding = NamedSharding(self.mesh, P("data"))
        self.state = jax.device_put(self.state, self.replicated)
        self.fn = jax.jit(
            counted,
            in_shardings=(self.replicated, self.data_sharding, self.replicated),
            out_shardings=(self.replicated, self.replicated),
            donate_argnums=(0,) if donate else (),
        )
        self.rng = jax.random.key(0)
        self.executables = {}
        self.cached_images = cached_images
        self.setup = setup

    def shard(self, batch: dict) -> dict:
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self.data_sharding, x), batch
        )

    def compile(self, batch):
        """The step compiled ahead of time for `batch`'s shapes (one trace, one compile)."""
        key = jax.tree.map(lambda x: (x.shape, x.dtype), batch)
        key = tuple(sorted((k, v) for k, v in key.items()))
        if key not in self.executables:
            self.executables[key] = self.fn.lower(self.state, batch, self.rng).compile()
        return self.executables[key]

    def __call__(self, batch) -> dict:
        """One step through the jitted function (its own cache: no retrace after the first)."""
        self.state, metrics = self.fn(self.state, batch, self.rng)
        return metrics

    def run_compiled(self, batch) -> dict:
        self.state, metrics = self.compile(batch)(self.state, batch, self.rng)
        return metrics

    def flops(self, batch) -> float:
        return compiled_flops(self.compile(batch))

    def lowered_flops(self, batch) -> float:
        """FLOPs of the traced step before XLA's optimisations (no compile)."""
        return compiled_flops(self.fn.lower(self.state, batch, self.rng))


def compiled_flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jaxlibs: one dict per program
        cost = cost[0]
    return float(cost.get("flops", 0.0))


def interleaved_times(fns: dict, repeats: int) -> dict:
    """Fastest seconds of each callable over `repeats` rounds, timed round-robin.

    Round-robin so that slow drifts in load hit all alike; the minimum because on a shared
    machine interference only ever adds time, in bursts that make medians of a few repeats
    jump by half (seen here: medians 1.3-1.9 s for one step whose fastest runs agree within 2%).
    """
    return common.fastest(fns, repeats)


def step_runner(step: StepFn, batch: dict):
    """A compiled, warmed-up zero-argument callable running one step to completion."""
    device_batch = step.shard(batch)
    jax.block_until_ready(step.run_compiled(device_batch))
    return lambda: jax.block_until_ready(step.run_compiled(device_batch))


def embed_images(setup: Setup, images: np.ndarray) -> np.ndarray:
    fn = jax.jit(lambda p, im: model.image_embeddings(p, setup.clip_config, im))
    return np.asarray(fn(setup.params["clip"], images))


def text_tower_flops(setup: Setup, n_strings: int) -> float:
    """FLOPs of the text tower on `n_strings` token sequences (what caching saves)."""
    tokens = jax.ShapeDtypeStruct(
        (n_strings, setup.clip_config.text.max_position_embeddings), jnp.int32
    )
    params = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), setup.params["clip"]
    )
    fn = jax.jit(lambda p, t: clip_lib.encode_text(p, setup.clip_config, t))
    return compiled_flops(fn.lower(params, tokens))  # dots dominate: no need to compile


def run(
    recipe: str,
    *,
    batch: int | None = None,
    repeats: int = 3,
    dtype: str | None = None,
    seed: int = 0,
    rephrase: bool | None = None,
    keep: dict | None = None,
) -> dict:
    """The grouped/naive, cached/uncached and FLOP figures for one recipe.

    `keep`, when given, receives the setup, the grouped batch and the trained step, so that
    `benchmarks/torch_step.py` can reuse the compiled step (build it with rephrase=False).
    """
    setup = make_setup(recipe, seed=seed, dtype=dtype)
    batch = batch or DEFAULT_BATCH[recipe]
    grouped, naive = make_batches(setup, batch, seed)
    mean_tasks = float(grouped["pair_mask"].sum(1).mean())

    # 1. grouped against naive, E_V trained.
    step = StepFn(setup, rephrase=rephrase)
    run_grouped = step_runner(step, grouped)
    run_naive = step_runner(step, naive)
    t = interleaved_times({"grouped": run_grouped, "naive": run_naive}, repeats)
    flops = step.flops(step.shard(grouped))

    # The trainer's path (plain jit calls with the state donated) traces once per shape.
    jit_step = StepFn(setup) if recipe != "vit_b32" else None
    if jit_step is not None:
        device_batch = jit_step.shard(grouped)
        for _ in range(3):
            jax.block_until_ready(jit_step(device_batch))
        assert jit_step.traces == 1, f"the step was traced {jit_step.traces} times for one shape"
        del jit_step

    # 2. the text tower in the step: the traced step's FLOPs against the same step with the
    # text tower's weights removed from the state (zero difference: nothing reads them).
    no_text = dataclasses.replace(
        setup,
        params={
            "clip": {k: v for k, v in setup.params["clip"].items() if not k.startswith("text")},
            "head": setup.params["head"],
        },
    )
    text_in_step = step.lowered_flops(step.shard(grouped)) - StepFn(
        no_text, rephrase=rephrase
    ).lowered_flops(step.shard(grouped))
    # If each pair's string went through the text tower inside the step instead.
    text_if_uncached = text_tower_flops(setup, int(grouped["pair_mask"].size))

    # E_V frozen: head-only step on cached embeddings against the step running the frozen tower.
    frozen_tower = StepFn(setup, train_vision=False, cached_images=False)
    cached = StepFn(setup, train_vision=False, cached_images=True)
    cached_batch = {k: v for k, v in grouped.items() if k != "image"}
    cached_batch["image_emb"] = embed_images(setup, grouped["image"])
    run_frozen = step_runner(frozen_tower, grouped)
    run_cached = step_runner(cached, cached_batch)
    t_frozen = interleaved_times({"frozen_tower": run_frozen, "cached": run_cached}, repeats)
    assert step.traces == 2 and frozen_tower.traces == 1 and cached.traces == 1
    if keep is not None:
        keep.update(setup=setup, grouped=grouped, step=step)
    return {
        "recipe": recipe,
        "clip": setup.clip_source,
        "dtype": model.compute_dtype(setup.config),
        "batch": batch,
        "task_slots": setup.task_slots,
        "mean_tasks": mean_tasks,
        "repeats": repeats,
        "grouped_s": t["grouped"],
        "naive_s": t["naive"],
        "grouped_pairs_s": batch * mean_tasks / t["grouped"],
        "naive_pairs_s": batch / t["naive"],
        "step_flops": flops,
        "step_flop_s": flops / t["grouped"],
        "text_flops_in_step": text_in_step,
        "text_flops_if_uncached": text_if_uncached,
        "frozen_tower_s": t_frozen["frozen_tower"],
        "cached_s": t_frozen["cached"],
        "images_per_s": batch / t["grouped"],
    }


def report(r: dict) -> list[str]:
    ratio = r["grouped_pairs_s"] / r["naive_pairs_s"]
    return [
        f"{r['recipe']}: CLIP {r['clip']}, {r['dtype']}, batch {r['batch']} images, "
        f"T={r['task_slots']} slots, {r['mean_tasks']:.2f} valid tasks per image",
        f"  step: grouped {r['grouped_s'] * 1e3:.1f} ms, naive {r['naive_s'] * 1e3:.1f} ms",
        f"  pairs/s: grouped {r['grouped_pairs_s']:.1f}, naive {r['naive_pairs_s']:.1f}: "
        f"{ratio:.2f}x (ideal {r['mean_tasks']:.2f}x, {ratio / r['mean_tasks']:.0%} of it)",
        f"  text tower FLOPs in the step: {r['text_flops_in_step']:.0f} "
        f"(running it per pair would add {r['text_flops_if_uncached'] / r['step_flops']:.1f}x "
        f"the step's FLOPs)",
        f"  E_V frozen: cached embeddings {r['cached_s'] * 1e3:.2f} ms vs frozen tower "
        f"{r['frozen_tower_s'] * 1e3:.1f} ms: {r['frozen_tower_s'] / r['cached_s']:.0f}x faster",
        f"  step FLOPs {r['step_flops'] / 1e9:.2f} G, {r['step_flop_s'] / 1e9:.1f} GFLOP/s",
    ]


def run_recipes(recipes=("vit_b32", "synthetic"), *, batch=None, repeats=3, dtype=None):
    """{"recipes": [run(recipe) for each]}: the form `benchmarks.run_all` reports."""
    results = []
    for recipe in recipes:
        results.append(run(recipe, batch=batch, repeats=repeats, dtype=dtype))
        print("\n".join(report(results[-1])), flush=True)
    return {"recipes": results}


def markdown(result: dict) -> str:
    return common.code_block(line for r in result["recipes"] for line in report(r))


def figures(result: dict) -> dict:
    out = {}
    for r in result["recipes"]:
        ratio = r["grouped_pairs_s"] / r["naive_pairs_s"] / r["mean_tasks"]
        out[f"{r['recipe']}: grouped / naive, of ideal"] = ratio
        out[f"{r['recipe']}: grouped step s"] = r["grouped_s"]
        out[f"{r['recipe']}: frozen tower / cached"] = r["frozen_tower_s"] / r["cached_s"]
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", nargs="+", default=list(RECIPES[:2]), choices=RECIPES)
    parser.add_argument("--batch", type=int, default=None, help="images per step")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dtype", default=None, help="override model.dtype (bfloat16)")
    common.add_output_args(parser, out=None)
    args = parser.parse_args(argv)
    result = run_recipes(args.recipe, batch=args.batch, repeats=args.repeats, dtype=args.dtype)
    return common.finish(args, "train_step", result, markdown(result))


if __name__ == "__main__":
    main()
