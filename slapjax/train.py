# Over 500 lines: one trainer, its sections in reading order (setup to command line).
"""Training SLAP: `train_and_evaluate(config, workdir)`.

    python -m slapjax train --exp smoke            # or: make train EXP=smoke
    python -m slapjax train --exp base --arg data=DIR,clip=CKPT --set train.batch_size=32

The loop and its surroundings, in sections: setup, data, cached image
embeddings, checkpoints, the loop, the command line. The step itself (freeze
rules, optimizer, loss, update, prediction) is `slapjax.train_step`.

The update is a pure `update(state, batch, rng) -> (state, metrics)` under
`jax.jit`, data parallel over a 1-D `Mesh(('data',))` of every device: the batch
is sharded on 'data' and the state replicated (what `pmap` used to do). On
several hosts `jax.distributed.initialize()` runs first and each process reads
its own shard of the data.

Which parameters train is decided by `config.freeze_rules` (regexes over
"clip/vision_model/..." paths, first match wins, every parameter must match).
Frozen parameters are not part of the optimizer: they live in `state.frozen`,
are saved once in `workdir/frozen/` and never change. When all CLIP parameters
are frozen, the image embeddings are computed once and the step is head-only.
The text tower never runs in the step: its embeddings are cached
(`slapjax.text_cache`) and gathered by task index.

A run folder is made once the inputs are checked and keeps the config it was
started with: resuming with another one is refused, naming each field, unless
every change is one `checkpoints.RESUMABLE` lists (then it is recorded in
config_history.jsonl). Each finished checkpoint step is sealed with a manifest
of checksums; a resume starts from the newest intact step.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import itertools
import json
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from tqdm import tqdm

from slapjax import augment as augment_lib
from slapjax import checkpoints, data_cache, files, input_pipeline, model, sharding, text_cache
from slapjax import clip as clip_lib
from slapjax import config as config_lib
from slapjax.checkpoints import merge_params
from slapjax.clip import CheckpointError
from slapjax.selection import Selection
from slapjax.train_step import (
    MODE_FIELDS,
    TextTables,
    TrainingError,
    TrainState,
    device_batch,
    effective_rules,
    evaluate_batches,
    init_clip,
    make_optimizer,
    make_predict,
    make_update,
    split_params,
    trainable_mask,
)

# =============================================================================
# Setup
# =============================================================================


def maybe_initialize_distributed() -> None:
    """Joins a multi-process job when the environment describes one.

    JAX's own variables (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
    JAX_PROCESS_ID) are read explicitly; SLURM and Cloud TPU jobs are detected
    by `jax.distributed.initialize()` itself.
    """
    if jax.distributed.is_initialized():
        return
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS") and int(env.get("JAX_NUM_PROCESSES", "1")) > 1:
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
    elif int(env.get("SLURM_NTASKS", "1")) > 1 or env.get("TPU_WORKER_HOSTNAMES", "").count(","):
        jax.distributed.initialize()


# =============================================================================
# Data
# =============================================================================


def check_data_dir(config) -> str:
    data_dir = config.data.dir
    if not data_dir:
        raise TrainingError(
            "config.data.dir is empty: give the TFDS directory written by "
            "`python -m data_pipeline build` (e.g. --arg data=/path or --set data.dir=/path). "
            "To make one from Ego-Exo4D: download the cooking takes (`egoexo -o ROOT --parts "
            "metadata annotations take_trajectory downscaled_takes/448`), then "
            "`python -m data_pipeline prepare --root ROOT --out DATA` and "
            "`python -m data_pipeline build --data DATA`."
        )
    if not os.path.exists(data_dir):
        raise TrainingError(f"config.data.dir {data_dir!r} does not exist")
    if config.clip.require_init and not config.clip.init:
        raise TrainingError(
            "config.clip.init is empty: give a CLIP checkpoint for E_V and E_L (--arg clip=PATH), "
            "a Hugging Face folder with config.json and model.safetensors (e.g. "
            "openai/clip-vit-base-patch32, fetched on a machine with internet by "
            "`huggingface-cli download openai/clip-vit-base-patch32 --local-dir DIR`) or "
            "OpenAI's ViT-B-32.pt."
        )
    return data_dir


# =============================================================================
# Cached image embeddings (E_V frozen)
# =============================================================================


class CachedImages:
    """Every training example with its image embedding, in memory.

    With E_V frozen the image tower is a constant function, so it runs once per
    image here and the step sees embeddings. Batches are drawn from a
    permutation seeded by (seed, epoch), so the iterator state is the position.
    """

    def __init__(self, examples: dict[str, np.ndarray], batch_size: int, seed: int):
        self.examples, self.batch_size, self.seed = examples, batch_size, seed
        self.n = len(examples["image_emb"])
        if self.n < batch_size:
            raise TrainingError(
                f"{self.n} training images, fewer than train.batch_size={batch_size}"
            )
        self.steps_per_epoch = self.n // batch_size
        self.position = 0

    def __iter__(self):
        return self

    def __next__(self):
        epoch, i = divmod(self.position, self.steps_per_epoch)
        order = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        idx = order[i * self.batch_size : (i + 1) * self.batch_size]
        self.position += 1
        return {k: v[idx] for k, v in self.examples.items()}

    def get_state(self) -> dict:
        return {"position": self.position}

    def set_state(self, state: dict) -> None:
        self.position = int(state["position"])


def embed_all_images(clip_params, clip_config, batches) -> dict[str, np.ndarray]:
    """Every example's fields the step reads, its target mixture (when the dataset has one)
    and its image embedding."""
    fn = jax.jit(lambda p, im: model.image_embeddings(p, clip_config, im))
    keep = ("target_mean", "target_sigma", "task_index", "task_mask", "task_seen", "heldout")
    out = {k: [] for k in (*keep, "image_emb")}
    for batch in tqdm(batches, desc="image embeddings (E_V frozen)"):
        for k in (*keep, *(k for k in MODE_FIELDS if k in batch)):
            out.setdefault(k, []).append(np.asarray(batch[k]))
        out["image_emb"].append(np.asarray(fn(clip_params, batch["image"])))
    return {k: np.concatenate(v) for k, v in out.items()}


# =============================================================================
# Checkpoints
# =============================================================================


# The run folder's layout, its frozen-parameter writer and its one reader (`restore`, and
# `load_params` without the step: evaluation, export, `init_from`) are slapjax.checkpoints.


def checkpoint_manager(workdir: str, config) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=config.train.keep_checkpoints, create=True)
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(workdir), checkpoints.CHECKPOINTS), options=options
    )


# =============================================================================
# The loop
# =============================================================================


class MetricWriter:
    """metrics.jsonl plus TensorBoard events; only process 0 writes."""

    def __init__(self, workdir: str):
        self.enabled = jax.process_index() == 0
        if self.enabled:
            from tensorboardX import SummaryWriter

            self.jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a")
            self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))

    def write(self, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()
        for k, v in metrics.items():
            self.tb.add_scalar(k, float(v), int(step))

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            self.tb.close()


def say(message: str) -> None:
    """A line for the user, on stderr (stdout is the final metrics), from process 0 only."""
    if jax.process_index() == 0:
        print(message, file=sys.stderr, flush=True)


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str,
    *,
    stop_after: int | None = None,
    progress: bool = True,
) -> dict:
    """Trains `config` in `workdir`, resuming from its latest checkpoint.

    `stop_after` ends the loop early after that many steps of this call (tests
    use it to simulate a killed run). Returns the final metrics.
    """
    maybe_initialize_distributed()
    workdir = os.path.abspath(workdir)
    # Before any work, and before the folder exists: a bad workdir, or a config the run
    # folder was not trained with, stops here and leaves the folder as it was.
    start, damaged = None, []
    try:
        checkpoints.check_workdir(workdir)
        config_changes = checkpoints.config_changes(config, workdir)
        if checkpoints.checkpoint_steps(workdir):
            # The newest intact step; damaged newer ones are named (and moved aside below).
            start, damaged, verified = checkpoints.pick_step(workdir, say=say)
            if not verified:
                say(checkpoints.unverified([checkpoints.step_dir(workdir, start)]))
            checkpoints.check_frozen(workdir)  # only export reads it, but damaged is damaged
    except checkpoints.RunError as e:
        raise TrainingError(str(e)) from None
    data_dir = check_data_dir(config)
    rng = jax.random.key(config.seed)

    # --- model, text cache, parameters -------------------------------------
    head = model.head_from_config(config)
    if config.init_from:
        # Fine-tuning: every parameter (and the CLIP architecture) from that run.
        try:
            parent, clip_config, params = checkpoints.load_params(config.init_from)
        except checkpoints.RunError as e:
            raise TrainingError(str(e)) from e
        if model.config_modes(parent) != head.modes:
            raise TrainingError(
                f"init_from {config.init_from!r} has a head of model.modes="
                f"{model.config_modes(parent)}, this config model.modes={head.modes}: fine-tune "
                "with the parent's recipe (e.g. parent=synthetic_modes for a mixture run)"
            )
        clip_config = clip_config.replace(**model.clip_options(config))
        if clip_config.scan_layers:
            params = {**params, "clip": clip_lib.stack_layers(params["clip"], clip_config)}
    else:
        clip_config, clip_params = init_clip(config, jax.random.fold_in(rng, 1))
        dummy = np.zeros((1, clip_config.projection_dim), np.float32)
        head_params = head.init(jax.random.fold_in(rng, 2), dummy, dummy[:, None])["params"]
        params = {"clip": clip_params, "head": jax.tree.map(np.asarray, head_params)}
    counts = clip_lib.param_counts(clip_config)
    how = f" (model.dtype auto on {jax.default_backend()})" if config.model.dtype == "auto" else ""
    say(
        f"model: E_V {counts['vision']:,}, E_L {counts['text']:,} and head "
        f"{model.count_params(params['head']):,} parameters; computing in {clip_config.dtype}"
        f"{how}, scan_layers={clip_config.scan_layers}, remat={clip_config.remat}"
    )
    try:
        task_table = input_pipeline.load_task_table(data_dir)
    except (OSError, ValueError) as e:  # not a dataset, or several: the message names it
        raise TrainingError(str(e)) from None
    tasks = task_table["tasks"]
    notice = model.resize_notice(task_table.get("image_size"), clip_config.vision.image_size)
    if notice:
        say(notice)
    if head.modes > 1:
        found = task_table.get("num_modes")
        say(
            f"head: a mixture of {head.modes} modes per task, trained on "
            + (
                f"the dataset's target mixtures (up to {found} modes)"
                if found
                else "each task's single region as one mode (the dataset has no target_modes)"
            )
        )
    text = text_cache.build(params["clip"], clip_config, tasks, progress=progress)
    mask = trainable_mask(params, effective_rules(config))
    cached_images = not any(m for k, m in mask.items() if k.startswith("clip/"))
    augment = augment_lib.from_config(config)  # None: every switch off
    if augment is not None and cached_images:
        say(augment_lib.cached_notice(augment))
        augment = None
    elif augment is not None:
        say(f"augment: {', '.join(augment.names)} on every training batch (slapjax.augment)")
    train_params, frozen_params = split_params(params, mask)

    # --- data ----------------------------------------------------------------
    n_devices, n_proc = jax.device_count(), jax.process_count()
    # One update reads accum_steps micro-batches of train.batch_size: the next
    # accum_steps x batch_size examples, in order (the loaders batch the effective batch).
    accum = int(config.train.get("accum_steps", 1))
    micro_batch = config.train.batch_size
    batch_size = micro_batch * accum
    if micro_batch % n_devices:
        raise TrainingError(
            f"train.batch_size={micro_batch} is not divisible by the {n_devices} devices"
        )
    local_batch = batch_size // n_proc
    # Fine-tuning on one demonstration uses all of its images (None: any block).
    train_heldout = None if config.data.train_on_heldout_images else False
    # Mesh (data, fsdp): the batch over both axes, the state by the fsdp rule (replicated
    # when mesh.fsdp is 1: data parallelism). See slapjax.sharding.
    try:
        mesh = sharding.make_mesh(config)
    except sharding.MeshError as e:
        raise TrainingError(str(e)) from None
    cache_mode = config.data.get("cache", "none")
    if cached_images:
        batches = input_pipeline.make_eval_loader(
            data_dir,
            batch_size=64 * n_proc,
            heldout=train_heldout,
            **Selection.from_config(config).loader_args(),
        )
        examples = embed_all_images(params["clip"], clip_config, batches)
        train_iter = CachedImages(examples, local_batch, config.seed + jax.process_index())
        steps_per_epoch = train_iter.n * n_proc // batch_size
    elif cache_mode != "none":
        try:  # the decoded images in host memory or on the devices (slapjax.data_cache)
            train_iter = data_cache.from_config(
                config, mesh=mesh, data_axis=sharding.BATCH_AXES, heldout=train_heldout, say=say
            )
        except ValueError as e:  # over data.cache_budget_gb, or too few examples
            raise TrainingError(str(e)) from None
        steps_per_epoch = train_iter.steps_per_epoch
    else:
        loader = input_pipeline.make_train_loader(
            data_dir,
            batch_size=batch_size,
            seed=config.seed,
            shuffle=True,
            heldout=train_heldout,
            worker_count=config.data.worker_count,
            **Selection.from_config(config).loader_args(),
        )
        n_train = len(
            input_pipeline.select_examples(
                data_dir, heldout=train_heldout, **Selection.from_config(config).loader_args()
            )
        )
        steps_per_epoch = n_train // batch_size
        train_iter = iter(loader)
    if steps_per_epoch < 1:
        raise TrainingError(f"fewer training images than one batch of {batch_size}")
    total_steps = config.train.epochs * steps_per_epoch

    # --- optimizer and state --------------------------------------------------
    optimizer = make_optimizer(config, total_steps, mask, params)
    text_tables = TextTables(
        jnp.asarray(text.embeddings),
        jnp.asarray(text.task_strings),
        jnp.asarray(text.task_num_strings),
    )
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=train_params,
        frozen=frozen_params,
        opt_state=optimizer.init(train_params),
        text=text_tables,
    )

    # --- sharding ------------------------------------------------------------
    replicated = sharding.replicated(mesh)
    data_sharding = sharding.batch_sharding(mesh, accum)
    state_sharding = sharding.state_shardings(mesh, state, config)
    state = jax.device_put(state, state_sharding)
    update = jax.jit(
        make_update(
            clip_config,
            head,
            optimizer,
            rephrase=config.data.rephrase,
            cached_images=cached_images,
            accum_steps=accum,
            augment=augment,
        ),
        in_shardings=(state_sharding, data_sharding, replicated),
        out_shardings=(state_sharding, replicated),
        donate_argnums=(0,),
    )

    def shard(batch):
        if accum > 1:  # [accum x B, ...] -> [accum, B, ...]: consecutive micro-batches
            batch = {k: v.reshape((accum, -1) + v.shape[1:]) for k, v in batch.items()}
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(data_sharding, x), batch
        )

    # --- checkpoint restore ---------------------------------------------------
    # The folder is made only now, once the inputs are good. Damaged steps are moved aside:
    # they would stop those steps from being saved again.
    os.makedirs(workdir, exist_ok=True)
    if jax.process_index() == 0:
        for step in damaged:
            say(f"moved damaged step {step} to {checkpoints.set_aside(workdir, step)}")
        for name, value in (
            (checkpoints.CONFIG, config.to_dict()),
            (checkpoints.CLIP_CONFIG, clip_config.to_hf()),
        ):  # written once: a resumed run keeps them (changes go to config_history.jsonl)
            if not os.path.exists(os.path.join(workdir, name)):
                files.atomic_write_json(os.path.join(workdir, name), value)
        if config_changes:
            when = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            entry = {"time": when, "step": int(start or 0), "changes": config_changes}
            checkpoints.record_config_change(workdir, entry)
            shown = ", ".join(f"{k} {v['old']} -> {v['new']}" for k, v in config_changes.items())
            say(f"resuming with {shown} (recorded in {checkpoints.CONFIG_HISTORY})")
    mngr = checkpoint_manager(workdir, config)
    checkpoints.save_frozen(workdir, jax.tree.map(np.asarray, frozen_params))
    if start is not None:
        try:
            with checkpoints.reading(checkpoints.step_dir(workdir, start), (ValueError,)):
                # Straight into this run's shardings, whatever mesh the step was saved on.
                restored = mngr.restore(
                    start,
                    args=ocp.args.Composite(
                        params=ocp.args.StandardRestore(abstract(state.params)),
                        opt_state=ocp.args.StandardRestore(abstract(state.opt_state)),
                        data=ocp.args.JsonRestore(),
                    ),
                )
        except checkpoints.CheckpointCorrupt as e:
            raise TrainingError(str(e)) from None
        except ValueError as e:
            raise TrainingError(
                f"{os.path.join(workdir, 'checkpoints', str(start))}: cannot resume, the "
                "checkpoint's parameters or optimizer state do not match this run's "
                f"({str(e).splitlines()[0]}). It was written with another config or an older "
                "slapjax (the optimizer state became slapjax.optim.AdamWState); use a new "
                "--workdir, or start from its weights with an experiment that reads a parent "
                "run's parameters (e.g. finetune_head's from=)."
            ) from e
        state = jax.device_put(
            state.replace(
                step=jnp.asarray(start, jnp.int32),
                params=restored["params"],
                opt_state=restored["opt_state"],
            ),
            state_sharding,
        )
        train_iter.set_state(_decode_iter_state(restored["data"]))
    start = int(start or 0)

    unsealed: list[int] = []  # saved steps whose files have no manifest yet

    def seal() -> None:
        # Only between saves: orbax has finished (and deleted what it drops), nothing writes.
        mngr.wait_until_finished()
        for step in unsealed:
            if jax.process_index() == 0 and checkpoints.step_dir(workdir, step).is_dir():
                checkpoints.write_manifest(checkpoints.step_dir(workdir, step))
        unsealed.clear()

    def save(step: int):
        seal()  # orbax's save waits for the previous one anyway
        unsealed.append(step)
        mngr.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(state.params),
                opt_state=ocp.args.StandardSave(state.opt_state),
                data=ocp.args.JsonSave(_encode_iter_state(train_iter.get_state())),
            ),
        )

    # --- evaluation -------------------------------------------------------------
    predict = make_predict(clip_config, head, cached_images=False)

    def run_eval(step: int) -> dict:
        """d_F on the held-out images, for unseen and for seen tasks."""
        batches = input_pipeline.make_eval_loader(
            data_dir,
            batch_size=64 * n_proc,
            heldout=True,
            **Selection.from_config(config).loader_args(),
        )
        if config.train.eval_batches:
            batches = itertools.islice(batches, config.train.eval_batches)
        # Whole on every host, also when 'fsdp' splits the state across hosts; placed once
        # on this process's first device, not sent with every batch.
        full = sharding.host_copy(mesh, (merge_params(state.params, state.frozen), state.text))
        return evaluate_batches(predict, *jax.device_put(full), batches)

    # --- loop -----------------------------------------------------------------
    writer = MetricWriter(workdir)
    end = total_steps if stop_after is None else min(total_steps, start + stop_after)
    pending: list[tuple[int, Any]] = []  # (step, metrics on device) since the last log
    last = {}
    bar = tqdm(
        total=total_steps,
        initial=start,
        desc="train",
        disable=not progress or jax.process_index() != 0,
        dynamic_ncols=True,
    )
    t0, s0 = time.perf_counter(), start
    param_norm = jax.jit(optax.global_norm)
    try:
        for step in range(start, end):
            if isinstance(train_iter, data_cache.DeviceCache):  # already on the devices
                batch = data_cache.step_batch(next(train_iter), use_heldout=train_heldout is None)
            else:
                batch = shard(device_batch(next(train_iter), use_heldout=train_heldout is None))
            state, metrics = update(state, batch, rng)
            pending.append((step + 1, metrics))
            done = step + 1
            if done % config.train.log_every == 0 or done == end:
                # One host sync per log interval; the exact failing step is still known.
                for s, m in pending:
                    loss = float(m["loss"])
                    if not np.isfinite(loss):
                        raise TrainingError(f"non-finite loss {loss} at step {s}")
                last = jax.device_get(pending[-1][1])
                # Once per log interval, not in the step: a whole extra pass over the weights.
                last["param_norm"] = float(param_norm(state.params))
                rate = (done - s0) / max(time.perf_counter() - t0, 1e-9)
                t0, s0 = time.perf_counter(), done
                writer.write(done, {**last, "steps_per_s": rate, "epoch": done / steps_per_epoch})
                bar.set_postfix(loss=f"{float(last['loss']):.3f}", steps_s=f"{rate:.2f}")
                pending = []
            bar.update(1)
            if done % config.train.checkpoint_every == 0 and done != end:
                save(done)
            if config.train.eval_every and done % config.train.eval_every == 0 and done != end:
                writer.write(done, run_eval(done))
        if end > start or start == 0:
            save(end)
        seal()
        final = {k: float(v) for k, v in last.items()}
        if end == total_steps:
            evals = run_eval(end)
            writer.write(end, evals)
            final.update(evals)
    finally:
        bar.close()
        writer.close()
        with contextlib.suppress(Exception):  # the error being raised is the one to report
            seal()  # the steps saved before a failure are as good as any
        mngr.close()
    final["step"] = end
    return final


def abstract(tree):
    """ShapeDtypeStructs with each array's sharding: an orbax restore target."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def _encode_iter_state(state) -> dict:
    if isinstance(state, bytes):
        return {"bytes": state.decode()}
    return {"json": state}


def _decode_iter_state(blob: dict):
    return blob["bytes"].encode() if "bytes" in blob else blob["json"]


# =============================================================================
# Command line
# =============================================================================


def one_line(error: BaseException) -> str:
    """An error's message on one line (a few library messages list items on several)."""
    return " ".join(line.strip() for line in str(error).splitlines() if line.strip())


def add_experiment_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--exp",
        default="smoke",
        help=f"experiment name, one of: {', '.join(config_lib.experiment_names())}",
    )
    parser.add_argument(
        "--arg", default=None, help="the experiment's switches, e.g. 'runlocal,data=DIR'"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field (repeatable), e.g. --set train.batch_size=8",
    )
    parser.add_argument("--workdir", default=None, help="run folder (default: runs/<exp>)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_experiment_flags(parser)
    args = parser.parse_args(argv)
    try:
        config = config_lib.load_experiment(args.exp, args.arg, args.set)  # numbers checked
        workdir = args.workdir or os.path.join("runs", args.exp)
        checkpoints.check_workdir(workdir)  # before the experiment makes any data
        experiment = importlib.import_module(f"experiments.{args.exp}")
        # Before the experiment's own work, which may use JAX: joining a job must come first.
        maybe_initialize_distributed()
        if hasattr(experiment, "prepare"):
            # e.g. generate the synthetic data it needs: once, by process 0, into the folder
            # every host reads; the others wait for it.
            if jax.process_index() == 0:
                experiment.prepare(config)
            if jax.process_count() > 1:
                multihost_utils.sync_global_devices(f"prepare {args.exp}")
        metrics = train_and_evaluate(config, workdir)
    except (config_lib.ConfigError, TrainingError, checkpoints.RunError, CheckpointError) as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # a file the library could not read or write; the error names it
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 1
    print(json.dumps(metrics, indent=2))
    print(f"run folder: {workdir}")
    return 0
