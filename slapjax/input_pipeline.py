"""grain input pipeline over the TFDS dataset of pre-rectified examples.

The dataset is written by `python -m data_pipeline build` (data_pipeline/
builder.py, whose docstring lists the features; their names and dtypes, and the
dataset's file names, are `slapjax.dataset_schema`). Here it is read without
TensorFlow, through `tfds.builder_from_directory(...).as_data_source()`, an
array_record random-access source that grain samples from.

    loader = make_train_loader(tfds_dir, batch_size=64, seed=0, heldout=False)
    it = iter(loader)
    batch = next(it)                       # dict of numpy arrays, leading dim 64
    state = it.get_state()                 # bytes; it.set_state(state) resumes

Batches hold every numeric feature of the dataset, with a leading batch dim:
`image` uint8 [B, S, S, 3] (left as uint8: the trainer normalises on device),
`kitchen_index`, `take_index`, `frame_index`, `active_target` int32 [B],
`position` float32 [B, 3], `yaw` float32 [B], `heldout` bool [B],
`target_mean` float32 [B, T, 3], `target_sigma` float32 [B, T],
`task_index` int32 [B, T], `task_seen`, `task_mask` bool [B, T], and, when
the dataset has them (`has_modes`; datasets built before mixture regions do
not, and their batches stay as they were), `target_modes` float32
[B, T, K, 5] and `target_mode_mask` bool [B, T, K] (`MODE_FEATURES`), and,
when the dataset has headings (`has_headings`; datasets from scenes prepared
before them do not), `target_heading` float32 [B, T, 2] and
`target_mode_heading` float32 [B, T, K, 2] (`HEADING_FEATURES`), plus
`example_index` int32 [B] (the record's position in the dataset, -1 for
padding) and `valid` bool [B] (False only for evaluation padding). The
string features (`kitchen`, `take_name`) are left out, so a batch can go to
the device as is; `load_task_table` maps the indices back to names. The
`still` flag (a moving frame of a dataset prepared with `--images all` is
not still) is a metadata column (`example_metadata`, True throughout for
datasets without it), not a batch field: select by it with `example_filter`.

`batch_size` is the global batch size: each JAX process yields
batch_size // process_count examples per batch from its own shard, ready for
`jax.make_array_from_process_local_data` on a ('data',) mesh.

Training iterators (`make_train_loader`) shuffle, repeat and drop the
remainder; their state is a few bytes (`get_state`/`set_state`), which the
trainer saves in every checkpoint step as a JSON item (`data`, through
`ocp.args.JsonSave`) and sets back on resume. A state only restores into a
loader with the same selection, seed and worker_count (each worker batches its
own records, so the order depends on it). Evaluation (`make_eval_loader`) is
one ordered pass over every selected example, in record order (TFDS's fixed
order, not frame order; use `example_index`/`take_index`/`frame_index` to join
results): the last batch is padded to full size with `valid=False` rows (zero
features, `task_mask` False), and every process yields the same number of
batches, so a multi-host evaluation step never waits on a process that ran out.

Examples are selected before sampling by `heldout` (True/False/None = any),
`kitchens` (names as in tasks.json) and an optional `example_filter`, a
callable given each example's metadata dict (every feature but `image`;
strings as str; it runs here, never in a worker). Selection reads the
metadata once per dataset and process, without decoding images; the samplers
then draw from the selected records only. With worker_count > 0 the batch
arrays are grain `SharedMemoryArray`s (numpy subclasses), and each worker
process exits within a second of the process that started it dying, even by
`kill -9` (`_exit_with_parent`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grain.python as grain
import numpy as np
import tensorflow_datasets as tfds

from slapjax import dataset_schema as schema

# The dataset's file names and features (`slapjax.dataset_schema`, which the builder writes
# by); `TASK_TABLE`, `MODE_FEATURES`, `HEADING_FEATURES`, `dataset_dir` and
# `load_task_table` are re-exported.
TASK_TABLE = schema.TASK_TABLE
MODE_FEATURES = schema.MODE_FEATURES
HEADING_FEATURES = schema.HEADING_FEATURES
dataset_dir = schema.dataset_dir
load_task_table = schema.load_task_table
_INFO = schema.DATASET_INFO

_STRING_FEATURES = schema.STRING_FEATURES
# dtype of each batch field; the TFDS source returns scalars as Python values.
_DTYPES = {
    **{
        k: f.dtype
        for k, f in schema.FEATURES.items()
        if k not in _STRING_FEATURES
        and k not in schema.OPTIONAL_FEATURES
        and k not in schema.METADATA_ONLY
    },
    **schema.BATCH_EXTRAS,
}
# Features only some datasets have: the mixture and heading targets, in batches exactly when
# the dataset has them.
_OPTIONAL_DTYPES = {k: schema.FEATURES[k].dtype for k in schema.OPTIONAL_FEATURES}
# Metadata columns that are not batch fields, with their value in older datasets.
_METADATA_DEFAULTS = {k: (schema.FEATURES[k].dtype, v) for k, v in schema.METADATA_ONLY.items()}


# ----------------------------------------------------------------------------
# Locating and reading the dataset.
# ----------------------------------------------------------------------------


def has_modes(data_dir) -> bool:
    """Whether the dataset has the mixture targets `MODE_FEATURES` (built with modes)."""
    builder = tfds.builder_from_directory(os.fspath(dataset_dir(data_dir)))
    return all(k in builder.info.features for k in MODE_FEATURES)


def has_headings(data_dir) -> bool:
    """Whether the dataset has the heading targets `HEADING_FEATURES` (built from scenes with
    headings)."""
    builder = tfds.builder_from_directory(os.fspath(dataset_dir(data_dir)))
    return all(k in builder.info.features for k in HEADING_FEATURES)


def data_source(data_dir, *, decode_images: bool = True):
    """The TFDS random-access source of the `train` split (all examples)."""
    builder = tfds.builder_from_directory(os.fspath(dataset_dir(data_dir)))
    decoders = None if decode_images else {"image": tfds.decode.SkipDecoding()}
    return builder.as_data_source(split="train", decoders=decoders)


@functools.lru_cache(maxsize=8)
def _metadata_columns(path: str, stamp: float) -> dict[str, np.ndarray]:
    del stamp  # part of the cache key only: a rebuilt dataset is read again
    source = data_source(path, decode_images=False)
    rows = []
    chunk = 1024
    for start in range(0, len(source), chunk):
        rows.extend(source.__getitems__(range(start, min(start + chunk, len(source)))))
    if not rows:
        raise ValueError(f"{path}: the dataset has no examples")
    columns = {}
    for key in rows[0]:
        if key == "image":
            continue
        values = [r[key] for r in rows]
        if key in _STRING_FEATURES:
            columns[key] = np.array([v.decode() if isinstance(v, bytes) else v for v in values])
        elif key in _METADATA_DEFAULTS:
            columns[key] = np.asarray(values, _METADATA_DEFAULTS[key][0])
        else:
            columns[key] = np.asarray(values, {**_DTYPES, **_OPTIONAL_DTYPES}[key])
    for key, (dtype, value) in _METADATA_DEFAULTS.items():
        columns.setdefault(key, np.full(len(rows), value, dtype))
    return columns


def example_metadata(data_dir) -> dict[str, np.ndarray]:
    """Every feature but `image`, as columns over the dataset's records (cached).

    `still` is always a column: True throughout for a dataset built before the feature.
    """
    path = dataset_dir(data_dir)
    return _metadata_columns(os.fspath(path.resolve()), (path / _INFO).stat().st_mtime)


def select_examples(
    data_dir,
    *,
    heldout: bool | None = None,
    kitchens: Sequence[str] | None = None,
    example_filter: Callable[[dict[str, Any]], bool] | None = None,
) -> np.ndarray:
    """Record indices (ascending, int64) of the examples that pass every criterion."""
    meta = example_metadata(data_dir)
    keep = np.ones(len(meta["kitchen"]), bool)
    if heldout is not None:
        keep &= meta["heldout"] == bool(heldout)
    if kitchens is not None:
        if isinstance(kitchens, str):
            raise TypeError(
                f"kitchens must be a list of kitchen names, got the string {kitchens!r}"
            )
        known = set(load_task_table(data_dir)["kitchens"])
        unknown = sorted(set(kitchens) - known)
        if unknown:
            raise ValueError(f"unknown kitchens {unknown}; the dataset has {sorted(known)}")
        keep &= np.isin(meta["kitchen"], list(kitchens))
    if example_filter is not None:
        for i in np.flatnonzero(keep):
            row = {k: (v[i].item() if v[i].ndim == 0 else v[i]) for k, v in meta.items()}
            keep[i] = bool(example_filter(row))
    return np.flatnonzero(keep)


# ----------------------------------------------------------------------------
# grain sources and transforms.
# ----------------------------------------------------------------------------


# The parent watchdog of this process, once it runs as a grain worker.
_watchdog: threading.Thread | None = None


def _exit_with_parent(owner: int, poll_s: float = 0.5) -> None:
    """Ends this process (a grain worker) once `owner`, the process that started it, is gone.

    grain's workers stop only when told to; after a `kill -9` of the trainer nobody tells them
    and they wait on a full queue forever, holding their memory. grain has no option for this
    and its DataLoader takes no worker initialiser, so `_Selection` calls this when it is
    unpickled in a worker. A thread polls the parent: prctl(PR_SET_PDEATHSIG) would fire when
    the *thread* that spawned the worker ends, and grain spawns them from short-lived threads.
    """
    global _watchdog
    if _watchdog is not None:
        return
    parent = os.getppid()

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def watch():
        # Reparented (the parent exited, by any means) or the owner gone: nobody reads us.
        while os.getppid() == parent and alive(owner):
            time.sleep(poll_s)
        os._exit(1)

    _watchdog = threading.Thread(target=watch, name="slapjax-exit-with-parent", daemon=True)
    _watchdog.start()


class _Selection(grain.RandomAccessDataSource):
    """The records `indices` of a TFDS source, renumbered 0..len-1.

    Padding positions (at and past len(indices), up to `length`) return None. Unpickled in
    another process (a grain worker), it makes that process exit with its parent.
    """

    def __getstate__(self):
        return {**self.__dict__, "_owner": os.getpid()}

    def __setstate__(self, state):
        owner = state.pop("_owner", None)
        self.__dict__.update(state)
        if owner is not None and owner != os.getpid():
            _exit_with_parent(owner)

    def __init__(self, source, indices: np.ndarray, length: int | None = None):
        self._source = source
        self._indices = np.asarray(indices, np.int64)
        self._length = len(self._indices) if length is None else length

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, i):
        i = int(i)
        if i >= len(self._indices):
            return None
        j = int(self._indices[i])
        return dict(self._source[j], example_index=j)

    def __repr__(self) -> str:
        return (
            f"_Selection({len(self._indices)} of {len(self._source)} records, "
            f"length={self._length})"
        )


@dataclasses.dataclass(frozen=True)
class _ToArrays(grain.MapTransform):
    """Example dict from TFDS -> dict of typed numpy arrays; None -> a padding row."""

    pad: dict | None = None

    def map(self, example):
        if example is None:
            return dict(self.pad)
        out = {
            key: np.asarray(example[key], dtype) if key != "valid" else np.True_
            for key, dtype in _DTYPES.items()
        }
        for key, dtype in _OPTIONAL_DTYPES.items():
            if key in example:
                out[key] = np.asarray(example[key], dtype)
        return out


def _padding_row(source, index: int) -> dict:
    """A row shaped like record `index`, all zeros, with nothing valid in it."""
    row = _ToArrays().map(dict(source[index], example_index=index))
    row = {k: np.zeros_like(v) for k, v in row.items()}
    row["example_index"] = np.int32(-1)
    row["active_target"] = np.int32(-1)
    row["task_index"] = np.full_like(row["task_index"], -1)
    # sigma 1 rather than 0 keeps any unmasked arithmetic on padding finite.
    row["target_sigma"] = np.ones_like(row["target_sigma"])
    if "target_modes" in row:  # weight 0, the slot's mean 0 and sigma 1, as padded slots are
        row["target_modes"][..., 4] = 1.0
    return row


def _process(process_index, process_count) -> tuple[int, int]:
    if process_index is None or process_count is None:
        import jax  # only here: tests and tools pass the shard explicitly

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    return process_index, process_count


def _local_batch(batch_size: int, process_count: int) -> int:
    if batch_size <= 0 or batch_size % process_count:
        raise ValueError(
            f"batch_size {batch_size} must be a positive multiple of the "
            f"{process_count} JAX processes"
        )
    return batch_size // process_count


# ----------------------------------------------------------------------------
# Loaders.
# ----------------------------------------------------------------------------


def _loader(
    source, sampler, to_arrays, local, drop_remainder, worker_count, worker_buffer_size, threads
) -> grain.DataLoader:
    """Both loaders' DataLoader: decode (`to_arrays`), batches of `local` examples, and
    `threads` read threads prefetching four batches."""
    return grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[to_arrays, grain.Batch(batch_size=local, drop_remainder=drop_remainder)],
        worker_count=worker_count,
        worker_buffer_size=worker_buffer_size,
        read_options=grain.ReadOptions(num_threads=threads, prefetch_buffer_size=4 * local),
    )


def make_train_loader(
    data_dir,
    *,
    batch_size: int,
    seed: int,
    shuffle: bool = True,
    num_epochs: int | None = None,
    heldout: bool | None = False,
    kitchens: Sequence[str] | None = None,
    example_filter: Callable[[dict[str, Any]], bool] | None = None,
    worker_count: int = 0,
    worker_buffer_size: int = 2,
    read_threads: int = 8,
    process_index: int | None = None,
    process_count: int | None = None,
) -> grain.DataLoader:
    """Shuffled, repeated (num_epochs=None: forever) batches of the selected examples.

    By default only images outside the held-out blocks are used (`heldout=False`);
    pass `heldout=None` for all. Each process reads its own 1/process_count of
    the selection (the remainder dropped so shards are equal) and yields
    batch_size // process_count examples per batch, dropping the last partial
    batch of a finite run. `worker_count` > 0 decodes in that many child
    processes (they stop when the iterator is garbage collected); 0 decodes in
    this one. process_index/count default to jax.process_index()/count().
    """
    process_index, process_count = _process(process_index, process_count)
    local = _local_batch(batch_size, process_count)
    indices = select_examples(
        data_dir, heldout=heldout, kitchens=kitchens, example_filter=example_filter
    )
    if len(indices) < process_count * local:
        raise ValueError(
            f"{dataset_dir(data_dir)}: {len(indices)} selected examples are fewer "
            f"than one global batch of {batch_size}"
        )
    source = _Selection(data_source(data_dir), indices)
    shard = grain.ShardOptions(
        shard_index=process_index, shard_count=process_count, drop_remainder=True
    )
    sampler = grain.IndexSampler(
        num_records=len(source),
        shard_options=shard,
        shuffle=shuffle,
        num_epochs=num_epochs,
        seed=seed,
    )
    return _loader(
        source, sampler, _ToArrays(), local, True, worker_count, worker_buffer_size, read_threads
    )


def make_eval_loader(
    data_dir,
    *,
    batch_size: int,
    heldout: bool | None = None,
    kitchens: Sequence[str] | None = None,
    example_filter: Callable[[dict[str, Any]], bool] | None = None,
    worker_count: int = 0,
    worker_buffer_size: int = 2,
    read_threads: int = 8,
    process_index: int | None = None,
    process_count: int | None = None,
) -> grain.DataLoader:
    """One ordered pass over the selected examples (all of them by default).

    Process p gets the selected examples p, p + P, p + 2P, ... in dataset order;
    the padding rows (`valid` False) fill its last batch and, where the shards
    differ in size, give every process the same number of batches.
    """
    process_index, process_count = _process(process_index, process_count)
    local = _local_batch(batch_size, process_count)
    indices = select_examples(
        data_dir, heldout=heldout, kitchens=kitchens, example_filter=example_filter
    )
    if not len(indices):
        raise ValueError(
            f"{dataset_dir(data_dir)}: no examples match heldout={heldout}, "
            f"kitchens={kitchens}, example_filter={example_filter}"
        )
    num_batches = math.ceil(math.ceil(len(indices) / process_count) / local)
    tfds_source = data_source(data_dir)
    source = _Selection(
        tfds_source, indices[process_index::process_count], length=num_batches * local
    )
    decode = _ToArrays(_padding_row(tfds_source, int(indices[0])))
    sampler = grain.IndexSampler(
        num_records=len(source), shard_options=grain.NoSharding(), shuffle=False, num_epochs=1
    )
    return _loader(
        source, sampler, decode, local, False, worker_count, worker_buffer_size, read_threads
    )


# ----------------------------------------------------------------------------
# Decoding a whole selection at once (slapjax.data_cache).
# ----------------------------------------------------------------------------


def decode_examples(
    data_dir,
    indices: np.ndarray,
    *,
    features: Sequence[str] | None = None,
    threads: int = 8,
    chunk: int = 64,
) -> dict[str, np.ndarray]:
    """The records `indices`, decoded, as one array per feature, in the order given.

    `features` (default: every numeric feature of a batch but `valid`, `MODE_FEATURES` and
    `HEADING_FEATURES` when the dataset has them) names the columns kept.
    The JPEG decode runs in `threads` threads, `chunk` records each (the decoders release the
    GIL); the arrays are allocated once and each thread fills its own rows.
    """
    indices = np.asarray(indices, np.int64)
    source = data_source(data_dir)
    if not len(indices):
        raise ValueError(f"{dataset_dir(data_dir)}: no examples to decode")
    first = _ToArrays().map(dict(source[int(indices[0])], example_index=int(indices[0])))
    keys = tuple(features or (k for k in first if k != "valid"))
    missing = [k for k in keys if k not in first]
    if missing:
        raise KeyError(f"{dataset_dir(data_dir)}: the dataset has no features {missing}")
    out = {k: np.empty((len(indices), *first[k].shape), first[k].dtype) for k in keys}

    def fill(start: int) -> None:
        rows = indices[start : start + chunk]
        for i, ex in enumerate(source.__getitems__([int(j) for j in rows])):
            ex = _ToArrays().map(dict(ex, example_index=int(rows[i])))
            for k in keys:
                out[k][start + i] = ex[k]

    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(fill, range(0, len(indices), chunk)))
    return out
