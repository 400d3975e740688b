"""`Adapter`: a trained run that keeps predicting while a demonstration streams in.

    adapter = Adapter.from_workdir("runs/synthetic", AdapterConfig())
    for obs in stream:                  # StreamStart, Frame, TaskEvent, ..., StreamEnd
        adapter.observe(obs)
        mu, sigma = adapter.predict(images, ["wash the dishes"])   # any time, never waits
    adapter.wait(); adapter.close()

Frames: every pose goes through prepare's still-frame rule (`stills`); the still frames on
the image stride are kept (image, E_V embedding, pose; the `recent_frames` newest). When a
task's segment ends its region is fitted from the still poses seen so far, and an update
is queued: `steps_per_update` jitted steps of `train_step.make_update` (the trainer's loss,
mask and optimizer; the head only unless `train_vision`) on batches whose
1 - `replay_fraction` share are kept frames paired with every fitted task (targets
rectified into each frame, as the dataset builder does) and the rest examples of the
run's own training data (`replay`). `StreamEnd` queues a last update of `final_steps`.

Updates run in order on one background thread, each on a snapshot taken when it was
queued, so the parameters after a stream depend only on the stream and the seed, not on
timing. A finished update publishes its parameters by replacing one reference
(`Published`); `predict` reads that reference once, so it never waits for an update and
never mixes two versions.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from slapjax import input_pipeline, regions, text_cache, train_step
from slapjax import model as model_lib
from slapjax.checkpoints import merge_params
from slapjax.online import events
from slapjax.online.config import AdapterConfig
from slapjax.online.replay import ReplayBuffer
from slapjax.online.stills import StillRule, TaskRegions
from slapjax.run import Run, check_texts

EMBED_CHUNK = 64  # images per call of E_V (padded: one image, 8 or 64 compile once each)


# Jitted functions shared by every adapter of the same model and budgets (compiled once).
_JITS: dict = {}


def _jitted(key, make):
    if key not in _JITS:
        _JITS[key] = make()
    return _JITS[key]


def _predict_functions(clip_config, head):
    """Jitted (predict: params, images, e_l) and (embed: clip params, images)."""

    def predict(params, images, e_l):
        e_v = model_lib.image_embeddings(params["clip"], clip_config, images)
        e_l = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
        return head.apply({"params": params["head"]}, e_v, e_l)

    embed = jax.jit(lambda p, im: model_lib.image_embeddings(p, clip_config, im))
    return jax.jit(predict), embed


@dataclasses.dataclass(frozen=True)
class Published:
    """One version of the parameters, as predictions see it (never changed once made)."""

    version: int  # 0: the run's own parameters; n: after the n-th update
    params: dict  # {"clip", "head"}
    tasks_seen: int  # tasks with a region when the update was queued
    stream_time: float  # the stream time of the event that queued it


@dataclasses.dataclass
class Task:
    task_id: str
    text: str
    slot: int  # its row in the stream part of the text table
    region: regions.Region | None = None


@dataclasses.dataclass(frozen=True)
class _Request:
    number: int  # 1-based
    steps: int
    stream_time: float
    tasks_seen: int
    frames: dict  # arrays of the kept frames, with their targets [F, T, ...]
    text_emb: np.ndarray  # the stream tasks' rows of the text table


class Adapter:
    """See the module docstring."""

    def __init__(self, run: Run, config: AdapterConfig | None = None, data_dir=None):
        config = config or AdapterConfig()
        config.check()
        if int(getattr(run, "modes", run.config.model.get("modes", 1))) != 1:
            raise ValueError(f"{run.workdir}: online adaptation supports model.modes = 1 only")
        self.run, self.config = run, config
        self.data_dir = data_dir or run.config.data.dir
        self.rule = StillRule(
            config.velocity_threshold,
            config.min_still_frames,
            config.sample_fps,
            config.frame_stride,
        )
        self.regions = TaskRegions(self.rule)
        self.tasks: dict[str, Task] = {}
        self.frames: collections.deque = collections.deque(maxlen=config.recent_frames)
        self.fps = None
        self.take = None
        self.observed = 0  # observations consumed (a resumed stream skips this many)
        self.update_seconds: list[float] = []
        self.on_update: Callable[[Published, dict], None] | None = None
        self._stall = None  # tests: a threading.Event an update waits on before publishing
        self._text_lock = threading.Lock()

        tc = run.config.copy_and_resolve_references()
        tc.model.train_vision = bool(config.train_vision)
        tc.optim.lr, tc.optim.schedule, tc.optim.warmup_fraction = config.lr, "constant", 0.0
        tc.optim.vision_lr_mult, tc.optim.weight_decay = config.vision_lr_mult, config.weight_decay
        mask = train_step.trainable_mask(run.params, train_step.effective_rules(tc))
        self._trainable, self._frozen = train_step.split_params(run.params, mask)
        optimizer = train_step.make_optimizer(tc, 1, mask, run.params)
        self._opt_state = optimizer.init(self._trainable)
        self._step = 0
        rephrase = bool(run.config.data.rephrase)
        o = tc.optim
        key = (run.clip_config, repr(run.head), rephrase, config, tuple(sorted(mask.items())))
        key += tuple(
            o[k] for k in ("lr", "vision_lr_mult", "weight_decay", "b1", "b2", "grad_clip")
        )

        def make_steps():
            update = train_step.make_update(
                run.clip_config,
                run.head,
                optimizer,
                rephrase=rephrase,
                cached_images=not config.train_vision,
                mode_assignment=model_lib.config_mode_assignment(run.config),
                mode_assignment_single=model_lib.config_mode_assignment_single(run.config),
                # No heading term: the stream's targets are positions alone (a heading run's
                # heading head is left as trained).
                heading_weight=0.0,
                mode_assignment_trunk=model_lib.config_mode_assignment_trunk(run.config),
                mode_assignment_image=model_lib.config_mode_assignment_image(run.config),
            )
            rng_key = jax.random.PRNGKey(config.seed)

            def steps(state, batches):
                # Every step of one update in one call: one dispatch, the GIL free meanwhile.
                return jax.lax.scan(lambda st, b: update(st, b, rng_key), state, batches)

            return jax.jit(steps)

        self._update = _jitted(("update", *key), make_steps)
        # The loss reads cached embeddings unless E_V trains: the frozen CLIP stays out.
        keep = (lambda k: True) if config.train_vision else (lambda k: k != "clip")
        self._step_frozen = {k: v for k, v in self._frozen.items() if keep(k)}
        self._predict, self._embed = _jitted(
            ("predict", run.clip_config, repr(run.head)),
            lambda: _predict_functions(run.clip_config, run.head),
        )

        # The text table: the dataset's tasks (for replay) then the stream's, fixed in size.
        table = input_pipeline.load_task_table(self.data_dir)
        cache = text_cache.build(run.params["clip"], run.clip_config, table["tasks"], False)
        self._num_targets = max(int(table["num_targets"]), config.max_tasks)
        self._base_tasks = len(table["tasks"])
        width = cache.task_strings.shape[1]
        n_strings, cap = len(cache.strings), config.max_stream_tasks
        strings = np.zeros((self._base_tasks + cap, width), np.int32)
        strings[: self._base_tasks] = cache.task_strings
        strings[self._base_tasks :, 0] = n_strings + np.arange(cap)
        self._text_base = np.asarray(cache.embeddings, np.float32)
        self._text_stream = np.zeros((cap, self._text_base.shape[1]), np.float32)
        self._task_strings = jnp.asarray(strings)
        self._task_num = jnp.asarray(
            np.concatenate([cache.task_num_strings, np.ones(cap, np.int32)])
        )
        self.replay = ReplayBuffer.from_run(
            run.config, self.data_dir, config.replay_size, config.seed
        )
        embed = None if self._vision else (lambda im: self.embed_images(im, run.params))
        self.replay.pad(self._num_targets, embed)

        self._compile()
        self._published = Published(0, run.params, 0, 0.0)
        self._queue: queue.Queue = queue.Queue()
        self._requests = 0
        self._error: BaseException | None = None
        self._worker = threading.Thread(target=self._work, name="adapter-update", daemon=True)
        self._worker.start()

    @classmethod
    def from_workdir(cls, workdir: str, config: AdapterConfig | None = None, **kw) -> Adapter:
        return cls(Run.from_workdir(workdir), config, **kw)

    # ------------------------------------------------------------------ predictions

    @property
    def published(self) -> Published:
        return self._published

    def predict(self, images_uint8, texts) -> tuple[np.ndarray, np.ndarray]:
        """Like `Run.predict`, with the newest published parameters."""
        mu, sigma, _ = self.predict_versioned(images_uint8, texts)
        return mu, sigma

    def predict_versioned(self, images_uint8, texts):
        """(mu [B, T, 3], sigma [B, T], the version of the parameters that answered)."""
        published = self._published  # one read: every array below is of this version
        images = np.asarray(images_uint8)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(
                f"images must be [B, H, W, 3] uint8, got {images.dtype} {images.shape}"
            )
        texts = [texts] if isinstance(texts, str) else list(texts)
        if not texts:
            raise ValueError("predict needs at least one task string")
        e_l = self.text_embeddings(texts)
        mu, sigma = self._predict(published.params, jnp.asarray(images), jnp.asarray(e_l))
        return np.asarray(mu, np.float32), np.asarray(sigma, np.float32), published.version

    def text_embeddings(self, texts) -> np.ndarray:
        with self._text_lock:
            return self.run.text_embeddings(check_texts(texts, "tasks"))

    def embed_images(self, images, params=None) -> np.ndarray:
        """E_V embeddings [N, D] of uint8 images with `params` (default: the published ones)."""
        params = (params or self._published.params)["clip"]
        images = np.asarray(images)
        out = []
        size = EMBED_CHUNK if len(images) > 8 else (1 if len(images) == 1 else 8)
        for start in range(0, len(images), size):
            chunk = images[start : start + size]
            pad = np.zeros((size - len(chunk), *chunk.shape[1:]), chunk.dtype)
            emb = self._embed(params, jnp.asarray(np.concatenate([chunk, pad])))
            out.append(np.asarray(emb, np.float32)[: len(chunk)])
        if not out:
            return np.zeros((0, self._text_base.shape[1]), np.float32)
        return np.concatenate(out)

    def pairs(self, e_v, e_l, params=None) -> tuple[np.ndarray, np.ndarray]:
        """The head on P embedding pairs -> mu [P, 3], sigma [P]: `Run.pairs` with `params`
        (default: the published ones)."""
        return self.run.pairs(e_v, e_l, head=(params or self._published.params)["head"])

    # ------------------------------------------------------------------ observations

    def observe(self, obs) -> None:
        """Consumes one observation of the stream (see `slapjax.online.events`)."""
        self._raise_worker_error()
        if isinstance(obs, events.StreamStart):
            self.take, self.fps = obs.take, float(obs.fps)
        elif isinstance(obs, events.Frame):
            self._frame(obs)
        elif isinstance(obs, events.TaskEvent):
            self._task_event(obs)
        elif isinstance(obs, events.StreamEnd):
            if self.config.final_steps:
                self._enqueue(self.config.final_steps, obs.time_s)
        else:
            raise TypeError(f"observe: not an observation: {type(obs).__name__}")
        self.observed += 1

    def _frame(self, frame: events.Frame) -> None:
        if self.fps is None:
            raise ValueError("observe: a Frame before StreamStart (the stream's fps is unknown)")
        still = self.regions.add_pose(frame.time_s, frame.position, frame.speed)
        if not still or frame.image is None or frame.index % self.rule.stride(self.fps):
            return
        image = np.asarray(frame.image, np.uint8)
        emb = self.embed_images(image[None], self.run.params)[0] if not self._vision else None
        self.frames.append(
            {
                "index": int(frame.index),
                "time_s": float(frame.time_s),
                "position": np.asarray(frame.position, np.float64),
                "yaw": float(frame.yaw),
                "image_emb": emb,
                "image": image if self._vision else None,
            }
        )

    @property
    def _vision(self) -> bool:
        return bool(self.config.train_vision)

    def _task_event(self, event: events.TaskEvent) -> None:
        if event.kind not in events.KINDS:
            raise ValueError(f"TaskEvent.kind must be one of {events.KINDS}, got {event.kind!r}")
        if event.kind == "start":
            self.regions.start(event.task_id, event.time_s)
            return
        self.regions.end(event.task_id, event.time_s)
        region = self.regions.fit(event.task_id)
        if region is None:
            return  # too few still frames so far: prepare would drop it too
        task = self.tasks.get(event.task_id)
        if task is None:
            if len(self.tasks) >= self.config.max_stream_tasks:
                raise ValueError(
                    f"the stream has more than online.max_stream_tasks = "
                    f"{self.config.max_stream_tasks} tasks"
                )
            task = Task(event.task_id, event.text, len(self.tasks))
            self.tasks[event.task_id] = task
            self._text_stream[task.slot] = self.text_embeddings([event.text])[0]
        task.region = region
        self._enqueue(self.config.steps_per_update, event.time_s)

    def fitted(self) -> list[Task]:
        return [t for t in self.tasks.values() if t.region is not None]

    # ------------------------------------------------------------------ updates

    def _enqueue(self, steps: int, stream_time: float) -> None:
        fitted = self.fitted()[-self._num_targets :]
        if not fitted or not (len(self.frames) or len(self.replay)):
            return
        self._requests += 1
        request = _Request(
            self._requests,
            int(steps),
            float(stream_time),
            len(self.fitted()),
            self._frame_targets(fitted),
            self._text_stream.copy(),
        )
        self._queue.put(request)

    def _frame_targets(self, fitted: list[Task]) -> dict:
        """The kept frames with every fitted task rectified into each (like the builder)."""
        frames = list(self.frames)
        t = self._num_targets
        n = len(frames)
        out = {
            "target_mean": np.zeros((n, t, 3), np.float32),
            "target_sigma": np.ones((n, t), np.float32),
            "task_index": np.zeros((n, t), np.int32),
            "pair_mask": np.zeros((n, t), bool),
        }
        if not n:
            return out
        means = np.array([task.region.mean for task in fitted], np.float64)
        sigmas = np.array([task.region.sigma for task in fitted], np.float64)
        k = len(fitted)
        for i, f in enumerate(frames):
            mean, sigma = regions.region_to_ego(means, sigmas, f["position"], f["yaw"])
            out["target_mean"][i, :k] = mean
            out["target_sigma"][i, :k] = sigma
        out["task_index"][:, :k] = [self._base_tasks + task.slot for task in fitted]
        out["pair_mask"][:, :k] = True
        key = "image" if self._vision else "image_emb"
        out[key] = np.stack([f[key] for f in frames])
        return out

    def _compile(self) -> None:
        """Compiles the update step now (on a batch of no pairs), not in the first update."""
        t, b = self._num_targets, self.config.batch_size
        batch = {
            "target_mean": np.zeros((b, t, 3), np.float32),
            "target_sigma": np.ones((b, t), np.float32),
            "task_index": np.zeros((b, t), np.int32),
            "pair_mask": np.zeros((b, t), bool),
        }
        if self._vision:
            batch["image"] = np.zeros((b, self.run.image_size, self.run.image_size, 3), np.uint8)
        else:
            batch["image_emb"] = np.zeros((b, self._text_base.shape[1]), np.float32)
        state = self._state(self._text_stream)
        for steps in {self.config.steps_per_update, self.config.final_steps} - {0}:
            batches = {k: np.stack([v] * steps) for k, v in batch.items()}
            jax.block_until_ready(self._update(state, batches))

    def _state(self, text_stream: np.ndarray) -> train_step.TrainState:
        text = train_step.TextTables(
            embeddings=jnp.asarray(np.concatenate([self._text_base, text_stream])),
            task_strings=self._task_strings,
            task_num=self._task_num,
        )
        return train_step.TrainState(
            step=jnp.asarray(self._step, jnp.int32),
            params=self._trainable,
            frozen=self._step_frozen,
            opt_state=self._opt_state,
            text=text,
        )

    def _batch(self, request: _Request, rng: np.random.Generator) -> dict:
        b = self.config.batch_size
        n_frames = len(request.frames["pair_mask"])
        n_replay = int(round(self.config.replay_fraction * b)) if len(self.replay) else 0
        if not n_frames:
            n_replay = b if len(self.replay) else 0
        n_stream = b - n_replay
        parts = []
        keys = ("target_mean", "target_sigma", "task_index", "pair_mask")
        keys += ("image",) if self._vision else ("image_emb",)
        if n_stream:
            idx = rng.integers(0, n_frames, n_stream)
            parts.append({k: request.frames[k][idx] for k in keys})
        if n_replay:
            idx = self.replay.indices(n_replay)
            parts.append({k: self.replay.arrays[k][idx] for k in keys})
        return {k: np.concatenate([p[k] for p in parts]) for k in keys}

    def _work(self) -> None:
        while True:
            request = self._queue.get()
            if request is None:
                self._queue.task_done()
                return
            try:
                if self._error is None:
                    self._run_update(request)
            except BaseException as e:  # noqa: BLE001 -- raised again by observe/wait
                self._error = e
            finally:
                self._queue.task_done()

    def _run_update(self, request: _Request) -> None:
        start = time.perf_counter()
        state = self._state(request.text_emb)
        rng = np.random.default_rng([self.config.seed, 13, request.number])
        batches = [self._batch(request, rng) for _ in range(request.steps)]
        batches = {k: np.stack([b[k] for b in batches]) for k in batches[0]}
        state, metrics = self._update(state, batches)
        jax.block_until_ready(state.params)
        losses = np.asarray(metrics["loss"])
        seconds = time.perf_counter() - start
        params = merge_params(state.params, self._frozen)
        published = Published(request.number, params, request.tasks_seen, request.stream_time)
        if self._stall is not None:
            self._stall.wait()
        self._trainable, self._opt_state = state.params, state.opt_state
        self._step = int(state.step)
        self.update_seconds.append(seconds)
        self._published = published  # the swap: one reference, read once by predict
        if self.on_update is not None:
            loss = float(np.mean([float(v) for v in losses]))
            self.on_update(published, {"seconds": seconds, "loss": loss, "steps": request.steps})

    @property
    def updating(self) -> bool:
        """True while an update is queued or running."""
        return self._queue.unfinished_tasks > 0

    def wait(self) -> None:
        """Blocks until every queued update has been published; raises an update's error."""
        self._queue.join()
        self._raise_worker_error()

    def _raise_worker_error(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"an adapter update failed: {self._error!r}") from self._error

    def close(self) -> None:
        if self._worker.is_alive():
            self._queue.put(None)
            self._worker.join()

    def __enter__(self) -> Adapter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def trainable_params(self):
        """The trained leaves now (after the last finished update)."""
        return self._trainable
