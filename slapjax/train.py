# Over 500 lines: one trainer, its sections in reading order (setup to command line).
"""Training SLAP: `train_and_evaluate(config, workdir)`.

    python -m slapjax train --exp smoke            # or: make train EXP=smoke
    python -m slapjax train --exp base --arg data=DIR,clip=CKPT --set train.batch_size=32

`train_and_evaluate` reads in one sitting; its pieces, in sections: setup, the model,
the batches, the state and the step, evaluation, metrics, the loop, the command line. The
step itself (freeze rules, optimizer, loss, update, prediction) is `slapjax.train_step`;
the run folder (verify, make, restore, save, seal) is `slapjax.checkpoints.Checkpointer`.

The update is a pure `update(state, batch, rng) -> (state, metrics)` under
`jax.jit`, over a `Mesh(('data', 'fsdp'))` of every device (`slapjax.sharding`): the
batch split over both axes, the state replicated unless `mesh.fsdp` splits it. On
several hosts `jax.distributed.initialize()` runs first and each process reads
its own shard of the data.

Which parameters train is decided by `config.freeze_rules` (regexes over
"clip/vision_model/..." paths, first match wins, every parameter must match).
Frozen parameters are not part of the optimizer: they live in `state.frozen`,
are saved once in `workdir/frozen/` and never change. When all CLIP parameters
are frozen, the image embeddings are computed once and the step is head-only.
The text tower never runs in the step: its embeddings are cached
(`slapjax.text_cache`) and gathered by task index.

Whatever feeds the step (the grain loader, `data.cache` host or device, or the E_V-frozen
embeddings, a `data_cache.HostCache` of them), the loop sees one `Batches`: the step's
input on the devices, and the position a checkpoint saves.

A run folder is made once the inputs are checked and keeps the config it was
started with: resuming with another one is refused, naming each field, unless
every change is one `checkpoints.RESUMABLE` lists (then it is recorded in
config_history.jsonl). Each finished checkpoint step is sealed with a manifest
of checksums; a resume starts from the newest intact step and cuts metrics.jsonl back to
it. One trainer writes a run folder at a time (`slapjax.lock`); a storage failure (a full
disk, ...) ends the command in one `error:` line naming the path.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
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
    HEADING_FIELDS,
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


def say(message: str) -> None:
    """A line for the user, on stderr (stdout is the final metrics), from process 0 only."""
    if jax.process_index() == 0:
        print(message, file=sys.stderr, flush=True)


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


def make_mesh(config):
    """The (data, fsdp) mesh, once the micro-batch splits over every device."""
    if config.train.batch_size % jax.device_count():
        raise TrainingError(
            f"train.batch_size={config.train.batch_size} is not divisible by the "
            f"{jax.device_count()} devices"
        )
    try:
        return sharding.make_mesh(config)
    except sharding.MeshError as e:
        raise TrainingError(str(e)) from None


# =============================================================================
# The model
# =============================================================================


def init_params(config, head, rng) -> tuple[clip_lib.ClipConfig, dict]:
    """(clip_config, {"clip", "head"}): from `config.init_from`'s run when fine-tuning,
    else CLIP from `config.clip` and a new head."""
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
        if model.config_heading(parent) != head.heading:
            raise TrainingError(
                f"init_from {config.init_from!r} has a head of model.heading="
                f"{model.config_heading(parent)}, this config model.heading={head.heading}: "
                "fine-tune with the parent's model.heading"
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
    return clip_config, params


def load_tasks(data_dir, head, clip_config) -> list:
    """The dataset's task table, saying how it meets the model (image size, mixture)."""
    try:
        task_table = input_pipeline.load_task_table(data_dir)
    except (OSError, ValueError) as e:  # not a dataset, or several: the message names it
        raise TrainingError(str(e)) from None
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
    return task_table["tasks"]


# =============================================================================
# The batches
# =============================================================================


class Batches:
    """The step's batches for every `data.cache` mode, and the position a checkpoint keeps.

    `source` is the grain loader's iterator (`none`), a `data_cache.HostCache` (`host`, and
    the E_V-frozen image embeddings) or a `data_cache.DeviceCache` (`device`); `place` makes
    one of its batches the step's input on the devices.
    """

    def __init__(self, source: Iterator, steps_per_epoch: int, place: Callable[[Any], dict]):
        self.source, self.steps_per_epoch, self.place = source, steps_per_epoch, place

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return self.place(next(self.source))

    def get_state(self):
        return self.source.get_state()

    def set_state(self, state) -> None:
        self.source.set_state(state)


def embed_all_images(clip_params, clip_config, batches) -> dict[str, np.ndarray]:
    """Every example's fields the step reads, its target mixture (when the dataset has one)
    and its image embedding."""
    fn = jax.jit(lambda p, im: model.image_embeddings(p, clip_config, im))
    keep = ("target_mean", "target_sigma", "task_index", "task_mask", "task_seen", "heldout")
    out = {k: [] for k in (*keep, "image_emb")}
    for batch in tqdm(batches, desc="image embeddings (E_V frozen)"):
        for k in (*keep, *(k for k in (*MODE_FIELDS, *HEADING_FIELDS) if k in batch)):
            out.setdefault(k, []).append(np.asarray(batch[k]))
        out["image_emb"].append(np.asarray(fn(clip_params, batch["image"])))
    return {k: np.concatenate(v) for k, v in out.items()}


def make_batches(config, data_dir, mesh, clip_config, clip_params, *, cached_images: bool):
    """The training `Batches` of one update (train.batch_size x train.accum_steps examples,
    read in that order as consecutive micro-batches).

    E_V frozen (`cached_images`): every image is embedded once, each process its own part of
    the selection, and batches are drawn from those embeddings; otherwise `data.cache`
    chooses the decoded images in host or device memory (`slapjax.data_cache`) or the grain
    loader.
    """
    accum = int(config.train.get("accum_steps", 1))
    batch_size, n_proc = config.train.batch_size * accum, jax.process_count()
    # Fine-tuning on one demonstration uses all of its images (None: any block).
    heldout = None if config.data.train_on_heldout_images else False
    use_heldout = heldout is None
    selection = Selection.from_config(config).loader_args()
    data_sharding = sharding.batch_sharding(mesh, accum)

    def from_host(batch):  # this process's rows [accum x B / P, ...] -> the global batch
        batch = device_batch(batch, use_heldout=use_heldout)
        if accum > 1:  # [accum x B, ...] -> [accum, B, ...]: consecutive micro-batches
            batch = {k: v.reshape((accum, -1) + v.shape[1:]) for k, v in batch.items()}
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(data_sharding, x), batch
        )

    mode = config.data.get("cache", "none")
    if cached_images:
        loader = input_pipeline.make_eval_loader(
            data_dir, batch_size=64 * n_proc, heldout=heldout, **selection
        )
        examples = embed_all_images(clip_params, clip_config, loader)
        try:
            source = data_cache.HostCache(
                examples, batch_size, config.seed, jax.process_index(), n_proc, accum, sharded=True
            )
        except ValueError as e:  # fewer examples than one batch
            raise TrainingError(str(e)) from None
        return Batches(source, source.steps_per_epoch, from_host)
    if mode != "none":
        try:  # the decoded images in host memory or on the devices (slapjax.data_cache)
            source = data_cache.from_config(
                config, mesh=mesh, data_axis=sharding.BATCH_AXES, heldout=heldout, say=say
            )
        except ValueError as e:  # over data.cache_budget_gb, or too few examples
            raise TrainingError(str(e)) from None
        if mode == "host":
            return Batches(source, source.steps_per_epoch, from_host)
        # Already on the devices: only the pair mask is made, there.
        place = lambda b: data_cache.step_batch(b, use_heldout=use_heldout)  # noqa: E731
        return Batches(source, source.steps_per_epoch, place)
    loader = input_pipeline.make_train_loader(
        data_dir,
        batch_size=batch_size,
        seed=config.seed,
        shuffle=True,
        heldout=heldout,
        worker_count=config.data.worker_count,
        **selection,
    )
    n_train = len(input_pipeline.select_examples(data_dir, heldout=heldout, **selection))
    if n_train < batch_size:
        raise TrainingError(f"fewer training images than one batch of {batch_size}")
    return Batches(iter(loader), n_train // batch_size, from_host)


# =============================================================================
# The state and the step
# =============================================================================


def init_state(config, params, mask, text, total_steps: int, mesh):
    """(state on the mesh, its shardings, the optimizer, the frozen parameters on the host).

    The trainable parameters and their optimizer state are the state's `params` and
    `opt_state`; the frozen ones ride along in `frozen`; the text tower's cached
    embeddings are its `text` tables."""
    train_params, frozen = split_params(params, mask)
    optimizer = make_optimizer(config, total_steps, mask, params)
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=train_params,
        frozen=frozen,
        opt_state=optimizer.init(train_params),
        text=TextTables(
            jnp.asarray(text.embeddings),
            jnp.asarray(text.task_strings),
            jnp.asarray(text.task_num_strings),
        ),
    )
    # Mesh (data, fsdp): the batch over both axes, the state by the fsdp rule (replicated
    # when mesh.fsdp is 1: data parallelism). See slapjax.sharding.
    state_sharding = sharding.state_shardings(mesh, state, config)
    return jax.device_put(state, state_sharding), state_sharding, optimizer, frozen


def make_augment(config, cached_images: bool, say):
    """The training batches' augmentation (slapjax.augment), or None: every switch off, or
    E_V frozen with its embeddings cached (no image left to augment: said once)."""
    augment = augment_lib.from_config(config)
    if augment is not None and cached_images:
        say(augment_lib.cached_notice(augment))
        return None
    if augment is not None:
        say(f"augment: {', '.join(augment.names)} on every training batch (slapjax.augment)")
    return augment


def compile_update(
    config, clip_config, head, optimizer, mesh, state_sharding, cached_images, augment=None
):
    """The jitted update(state, batch, rng): the state donated, the batch on the data axes;
    `augment` (slapjax.augment, None: off) transforms each training batch inside the step."""
    accum = int(config.train.get("accum_steps", 1))
    replicated = sharding.replicated(mesh)
    return jax.jit(
        make_update(
            clip_config,
            head,
            optimizer,
            rephrase=config.data.rephrase,
            cached_images=cached_images,
            accum_steps=accum,
            augment=augment,
            mode_assignment=model.config_mode_assignment(config),
            mode_assignment_single=model.config_mode_assignment_single(config),
            heading_weight=model.config_heading_weight(config) if head.heading else 0.0,
            mode_assignment_trunk=model.config_mode_assignment_trunk(config),
            mode_assignment_image=model.config_mode_assignment_image(config),
        ),
        in_shardings=(state_sharding, sharding.batch_sharding(mesh, accum), replicated),
        out_shardings=(state_sharding, replicated),
        donate_argnums=(0,),
    )


# =============================================================================
# Evaluation
# =============================================================================


def make_evaluator(config, data_dir, clip_config, head, mesh) -> Callable[[TrainState], dict]:
    """evaluate(state): d_F on the held-out images, for unseen and for seen tasks."""
    predict = make_predict(clip_config, head, cached_images=False)
    selection = Selection.from_config(config).loader_args()

    def evaluate(state) -> dict:
        batches = input_pipeline.make_eval_loader(
            data_dir, batch_size=64 * jax.process_count(), heldout=True, **selection
        )
        if config.train.eval_batches:
            batches = itertools.islice(batches, config.train.eval_batches)
        # Whole on every host, also when 'fsdp' splits the state across hosts; placed once
        # on this process's first device, not sent with every batch.
        full = sharding.host_copy(mesh, (merge_params(state.params, state.frozen), state.text))
        return evaluate_batches(predict, *jax.device_put(full), batches)

    return evaluate


# =============================================================================
# Metrics
# =============================================================================


METRICS = "metrics.jsonl"


def cut_metrics(path: str, start: int) -> None:
    """Keeps the rows of metrics.jsonl up to step `start`, the step a run resumes from.

    The rows past it are a stopped attempt's (killed, or out of disk space): the resumed run
    writes those steps again, so every step appears once. A last line cut short is dropped.
    """
    if not os.path.exists(path):
        return
    with open(path, "rb") as f:
        lines = f.read().splitlines(keepends=True)
    kept = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:  # half a row, written as the disk filled up or the process died
            continue
        if isinstance(row, dict) and int(row.get("step", 0)) <= start and line.endswith(b"\n"):
            kept.append(line)
    if len(kept) != len(lines):
        with files.writing(path, "cutting it back to the restored step"):
            files.atomic_write_bytes(path, b"".join(kept))


class MetricWriter:
    """metrics.jsonl plus TensorBoard events; only process 0 writes.

    Made for a run that starts at step `start` (0: a new one), it first cuts metrics.jsonl
    back to that step. A storage failure writing a row is one StorageError naming the file.
    """

    def __init__(self, workdir: str, start: int = 0):
        self.enabled = jax.process_index() == 0
        self.path = os.path.join(workdir, METRICS)
        if self.enabled:
            from slapjax.summaries import SummaryWriter

            cut_metrics(self.path, start)
            with files.writing(self.path, "opening it"):
                self.jsonl = open(self.path, "a")
            self.tb = SummaryWriter(os.path.join(workdir, "tensorboard"))

    def write(self, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        with files.writing(self.path, f"writing the metrics of step {int(step)}"):
            self.jsonl.write(json.dumps(row) + "\n")
            self.jsonl.flush()
        for k, v in metrics.items():
            self.tb.add_scalar(k, float(v), int(step))

    def close(self) -> None:
        if self.enabled:
            # A row that could not be flushed would fail again here: the write reported it.
            with contextlib.suppress(OSError):
                self.jsonl.close()
            self.tb.close()


class TrainLog:
    """The loop's record: every train.log_every steps (and the last), the step metrics are
    checked finite, fetched and written with the parameter norm, the rate and the epoch;
    a progress bar on process 0. `last` holds the newest metrics written."""

    def __init__(self, workdir, config, start, total, steps_per_epoch, progress: bool):
        self.writer, self.every, self.steps_per_epoch = (
            MetricWriter(workdir, start),
            config.train.log_every,
            steps_per_epoch,
        )
        self.pending: list[tuple[int, Any]] = []  # (step, metrics on device) since the last log
        self.last: dict = {}
        self.bar = tqdm(
            total=total,
            initial=start,
            desc="train",
            disable=not progress or jax.process_index() != 0,
            dynamic_ncols=True,
        )
        self.t0, self.s0 = time.perf_counter(), start
        self.param_norm = jax.jit(optax.global_norm)

    def step(self, done: int, metrics, params, *, last: bool) -> None:
        self.pending.append((done, metrics))
        if done % self.every == 0 or last:
            # One host sync per log interval; the exact failing step is still known.
            for s, m in self.pending:
                loss = float(m["loss"])
                if not np.isfinite(loss):
                    raise TrainingError(f"non-finite loss {loss} at step {s}")
            self.last = jax.device_get(self.pending[-1][1])
            # Once per log interval, not in the step: a whole extra pass over the weights.
            self.last["param_norm"] = float(self.param_norm(params))
            rate = (done - self.s0) / max(time.perf_counter() - self.t0, 1e-9)
            self.t0, self.s0 = time.perf_counter(), done
            epoch = done / self.steps_per_epoch
            self.writer.write(done, {**self.last, "steps_per_s": rate, "epoch": epoch})
            self.bar.set_postfix(loss=f"{float(self.last['loss']):.3f}", steps_s=f"{rate:.2f}")
            self.pending = []
        self.bar.update(1)

    def write(self, step: int, metrics: dict) -> None:
        self.writer.write(step, metrics)

    def __enter__(self) -> TrainLog:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
        self.writer.close()


# =============================================================================
# The loop
# =============================================================================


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
    # Before any work, and before the folder exists: a bad workdir, a config the run folder
    # was not trained with, or a damaged one, stops here and leaves the folder as it was.
    try:
        ckpt = checkpoints.Checkpointer(workdir, config, say=say)
    except checkpoints.RunError as e:
        raise TrainingError(str(e)) from None
    # The folder's lock (one writer) is held from here to the end, also on failure.
    with ckpt:
        data_dir = check_data_dir(config)
        rng = jax.random.key(config.seed)

        # --- model, text cache, parameters -------------------------------------
        head = model.head_from_config(config)
        clip_config, params = init_params(config, head, rng)
        tasks = load_tasks(data_dir, head, clip_config)
        text = text_cache.build(params["clip"], clip_config, tasks, progress=progress)
        mask = trainable_mask(params, effective_rules(config))
        cached_images = not any(m for k, m in mask.items() if k.startswith("clip/"))
        augment = make_augment(config, cached_images, say)

        # --- data ----------------------------------------------------------------
        mesh = make_mesh(config)
        batches = make_batches(
            config, data_dir, mesh, clip_config, params["clip"], cached_images=cached_images
        )
        total_steps = config.train.epochs * batches.steps_per_epoch

        # --- state and step --------------------------------------------------------
        state, state_sharding, optimizer, frozen = init_state(
            config, params, mask, text, total_steps, mesh
        )
        update = compile_update(
            config, clip_config, head, optimizer, mesh, state_sharding, cached_images, augment
        )
        evaluate = make_evaluator(config, data_dir, clip_config, head, mesh)

        # --- run folder, and resume --------------------------------------------------
        ckpt.begin(clip_config, frozen)  # the folder is made only now, once the inputs are good
        if ckpt.start is not None:
            try:
                state, data_state = ckpt.restore(state)
            except checkpoints.RunError as e:
                raise TrainingError(str(e)) from e
            state = jax.device_put(state, state_sharding)
            batches.set_state(data_state)
        start = int(ckpt.start or 0)

        # --- loop -----------------------------------------------------------------
        end = total_steps if stop_after is None else min(total_steps, start + stop_after)
        tc = config.train
        log = TrainLog(workdir, config, start, total_steps, batches.steps_per_epoch, progress)
        with log:
            for step in range(start, end):
                state, metrics = update(state, next(batches), rng)
                done = step + 1
                log.step(done, metrics, state.params, last=done == end)
                if done % tc.checkpoint_every == 0 and done != end:
                    ckpt.save(done, state, batches.get_state())
                if tc.eval_every and done % tc.eval_every == 0 and done != end:
                    log.write(done, evaluate(state))
            if end > start or start == 0:
                ckpt.save(end, state, batches.get_state())
            ckpt.seal()
            final = {k: float(v) for k, v in log.last.items()}
            if end == total_steps:
                evals = evaluate(state)
                log.write(end, evals)
                final.update(evals)
    final["step"] = end
    return final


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
        help=f"experiment: a name ({', '.join(config_lib.experiment_names())}) or a file's path",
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
        workdir = args.workdir or config_lib.run_folder(args.exp)
        checkpoints.check_workdir(workdir)  # before the experiment makes any data
        experiment = config_lib.experiment_module(args.exp)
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
    except Exception as e:  # a storage failure in a wrapped form no writer above named
        reason = files.storage_reason(e)
        if reason is None:
            raise
        print(f"error: {workdir}: {reason} ({one_line(e)[:300]})", file=sys.stderr)
        return 1
    print(json.dumps(metrics, indent=2))
    print(f"run folder: {workdir}")
    return 0
