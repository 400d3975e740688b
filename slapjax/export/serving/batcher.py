"""Dynamic batching: requests that arrive together share one forward pass on the device.

Each request, once its image is decoded and cropped, is a `Job` in one queue. A single task
on the event loop takes the oldest job, adds every job already waiting up to `max_batch`,
and while more requests are on their way (being read or decoded: `Batcher.coming`) waits
for them, never past `max_wait` after the oldest job arrived. The batch then runs on one
worker thread (so the event loop keeps reading requests meanwhile, and the device sees one
batch at a time), and each job's future gets its own rows of the answer.

A lone client pays no wait at all: with nothing on its way the batch of one goes at once.
`max_batch = 1` turns batching off (the load test's baseline). The queue holds at most
`max_queue` jobs; past that a request is refused (`Overloaded`, a 503) rather than queued
without bound.

`TextCache` is the bounded LRU of task embeddings that the predictor uses as its cache.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator, MutableMapping

import numpy as np


class Overloaded(Exception):
    """The queue is full; the client should retry later."""


@dataclasses.dataclass
class Job:
    image: np.ndarray  # uint8 [S, S, 3], already cropped to the model's size
    tasks: list[str]
    future: asyncio.Future
    arrived: float  # time.monotonic()


class Batcher:
    """Collects jobs into batches for `run_batch(images, task_lists) -> [answer per job]`.

    `run_batch` runs on the batcher's one worker thread; `on_batch(size, seconds)` is told
    about each batch after it ran (for the metrics).
    """

    def __init__(
        self,
        run_batch: Callable[[list[np.ndarray], list[list[str]]], list],
        max_batch: int,
        max_wait_s: float,
        max_queue: int,
        on_batch: Callable[[int, float], None] | None = None,
    ):
        if max_batch < 1 or max_wait_s < 0 or max_queue < 1:
            raise ValueError(f"bad batcher settings {max_batch=}, {max_wait_s=}, {max_queue=}")
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.on_batch = on_batch
        self._queue: asyncio.Queue[Job | None] = asyncio.Queue()
        self._coming = 0
        self._changed = asyncio.Event()  # set when a job arrives or a coming request is done
        self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="slap-device")
        self._task: asyncio.Task | None = None

    @property
    def depth(self) -> int:
        """Jobs waiting for a batch."""
        return self._queue.qsize()

    def start(self) -> None:
        """Starts the batching task on the running event loop."""
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="slap-batcher")

    async def stop(self) -> None:
        """Answers every job already queued, then stops the task and the worker thread."""
        if self._task is not None:
            self._queue.put_nowait(None)  # after every queued job
            await self._task
            self._task = None
        self._worker.shutdown(wait=True)

    @contextlib.contextmanager
    def coming(self) -> Iterator[None]:
        """Marks a request as on its way (being read or decoded) while the block runs."""
        self._coming += 1
        try:
            yield
        finally:
            self._coming -= 1
            self._changed.set()

    async def submit(self, image: np.ndarray, tasks: list[str]):
        """Queues one image and its tasks; returns its answer (or raises its error)."""
        if self._task is None or self._task.done():
            raise RuntimeError("the batcher is not running")
        if self._queue.qsize() >= self.max_queue:
            raise Overloaded(f"{self._queue.qsize()} requests are waiting; retry later")
        future = asyncio.get_running_loop().create_future()
        self._queue.put_nowait(Job(image, tasks, future, time.monotonic()))
        self._changed.set()
        return await future

    # -------------------------------------------------------------------------

    async def _collect(self, first: Job) -> tuple[list[Job], bool]:
        """The batch that starts with `first`; True as well when the stop marker was seen."""
        batch, deadline = [first], first.arrived + self.max_wait_s
        while len(batch) < self.max_batch:
            if not self._queue.empty():
                job = self._queue.get_nowait()
                if job is None:
                    return batch, True
                batch.append(job)
                continue
            left = deadline - time.monotonic()
            if self._coming == 0 or left <= 0:
                break  # nothing on its way, or waited long enough
            # Woken by the next job or by a coming request that ended otherwise (a 4xx).
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), timeout=left)
            except TimeoutError:
                break
        return batch, False

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        stopping = False
        while not stopping:
            first = await self._queue.get()
            if first is None:
                break
            batch, stopping = await self._collect(first)
            start = time.perf_counter()
            try:
                answers = await loop.run_in_executor(
                    self._worker,
                    self.run_batch,
                    [job.image for job in batch],
                    [job.tasks for job in batch],
                )
            except Exception as e:  # the request gets a 500; the service goes on
                for job in batch:
                    if not job.future.done():
                        job.future.set_exception(e)
                continue
            if self.on_batch is not None:
                self.on_batch(len(batch), time.perf_counter() - start)
            for job, answer in zip(batch, answers, strict=True):
                if not job.future.done():  # done: its client went away (cancelled)
                    job.future.set_result(answer)


class TextCache(MutableMapping):
    """A bounded least-recently-used mapping, counting hits and misses (thread-safe).

    The predictor looks each distinct task string up once per batch (`in`, then `[]` for a
    hit) and stores the ones it had to embed, so `hits` and `misses` count strings.
    """

    def __init__(self, max_entries: int):
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = max_entries
        self.hits = 0
        self.misses = 0
        self._data: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def __getitem__(self, key):
        with self._lock:
            value = self._data[key]
            self._data.move_to_end(key)
            self.hits += 1
            return value

    def __setitem__(self, key, value):
        with self._lock:
            if key not in self._data:
                self.misses += 1
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self.max_entries:
                self._data.popitem(last=False)

    def __delitem__(self, key):
        with self._lock:
            del self._data[key]

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._data

    def __iter__(self):
        with self._lock:
            return iter(list(self._data))

    def __len__(self) -> int:
        return len(self._data)

    def reset(self) -> None:
        """Empties the cache and its counts (after the warm-up)."""
        with self._lock:
            self._data.clear()
            self.hits = self.misses = 0
