"""The training set decoded once and held in memory: `data.cache = "device" | "host" | "none"`.

    it = data_cache.from_config(config, mesh=mesh, heldout=False)   # None for "none"
    batch = next(it)             # the features the step reads, leading dim = the global batch
    state = it.get_state()       # {"epoch", "position", ...}; it.set_state(state) resumes

`none` is the grain loader of `slapjax.input_pipeline`, untouched. `host` decodes the selected
training examples once (`input_pipeline.decode_examples`, in threads) into numpy arrays and
gathers each batch on the host. `device` puts those arrays on the accelerators and gathers
each batch there by index, so a step waits on no decode and no host-to-device copy of images:
the host sends only the batch's indices.

Placement (`device`): the decoded size is estimated from the dataset's metadata before
anything is decoded (`example_bytes` times the selected examples) and compared with
`data.cache_budget_gb`, a budget per device. When one copy fits it is *replicated* on every
device; otherwise it is *sharded* over the mesh's 'data' axis when one shard fits; otherwise
the loader refuses at once, naming both figures (`CacheBudgetError`). `host` checks the whole
copy against the same budget (host memory).

The order (`EpochOrder`): epoch e of n examples is
`np.random.default_rng([seed, e]).permutation(n)`, step i takes its rows i*B..(i+1)*B-1 and the
remainder of an epoch is dropped. Sharded over S devices, shard s holds the selection's
positions s, s+S, s+2S, ... (m = n // S of them, the rest dropped like grain's
`drop_remainder`) and draws B/S rows per step from its own `default_rng([seed + s, e])`
permutation of m. Either way step i's global batch is B positions, shard-major. The trainer's
E_V-frozen image embeddings are a `HostCache` sharded the same way, one shard per process.

With gradient accumulation (`accum` micro-batches of B per update) the update's batch is
accum x B positions, and micro-batch k takes B/S consecutive draws of each shard (replicated:
positions k*B..(k+1)*B-1 of the update's rows, as the trainer's reshape makes them); device
batches come as [accum, B, ...] sharded on the second axis. The batch may be split over
several mesh axes (`data_axis=("data", "fsdp")`); a shard is then one device of their product,
numbered row-major as `P(("data", "fsdp"))` numbers them.

Several processes (`jax.process_count()` P): each process yields the rows p*B/P..(p+1)*B/P-1
of every global (micro-)batch, so the P processes together yield the one-process batch.
Sharded, the mesh must give each process whole, consecutive shards (S a multiple of P, as a
mesh over `jax.devices()` does); its rows are then exactly its own shards' draws, and it
decodes only those shards. `host` and replicated `device` decode the whole selection in every
process.

A state is `{"epoch", "position", "examples", "batch_size", "seed", "shards"}`: it restores
into a loader with the same selection, batch size, seed and shard count, and refuses another.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from slapjax import input_pipeline, train_step
from slapjax.selection import Selection

MODES = ("none", "host", "device")
# What the train step reads (train_step.device_batch) and what the tests join on; plus
# `input_pipeline.MODE_FEATURES` and `HEADING_FEATURES` when the dataset has them (`features`).
FEATURES = (
    "image",
    "target_mean",
    "target_sigma",
    "task_index",
    "task_mask",
    "task_seen",
    "heldout",
    "example_index",
)


def features(data_dir) -> tuple[str, ...]:
    """The features cached for the dataset: FEATURES, and the mixture and heading targets if it
    has them."""
    modes = input_pipeline.MODE_FEATURES if input_pipeline.has_modes(data_dir) else ()
    heading = input_pipeline.HEADING_FEATURES if input_pipeline.has_headings(data_dir) else ()
    return FEATURES + tuple(modes) + tuple(heading)


class CacheBudgetError(ValueError):
    """The decoded training set does not fit data.cache_budget_gb."""


# =============================================================================
# Sizes and placement
# =============================================================================


def example_bytes(data_dir) -> int:
    """Decoded bytes of one cached example, from tasks.json (image size, task and mode slots)."""
    table = input_pipeline.load_task_table(data_dir)
    size, slots = int(table["image_size"]), int(table["num_targets"])
    # Datasets with mixture targets record K; older ones have none.
    modes = int(table.get("num_modes", 0)) if input_pipeline.has_modes(data_dir) else 0
    # Datasets with headings: 2 x f32 per slot and per mode.
    heading = 8 * (1 + modes) if input_pipeline.has_headings(data_dir) else 0
    # image uint8; per slot: mean 3 x f32, sigma f32, task i32, mask and seen bool, and per
    # mode 5 x f32 and a bool mask; heldout bool and example_index i32.
    return size * size * 3 + slots * (12 + 4 + 4 + 1 + 1 + modes * 21 + heading) + 1 + 4


def placement(mode: str, total: int, budget_gb: float, shards: int) -> str:
    """ "replicated" or "sharded" for `total` bytes under a per-device budget; raises if neither."""
    budget = float(budget_gb) * 1e9
    if total <= budget:
        return "replicated"
    per_shard = -(-total // max(shards, 1))
    if mode == "device" and shards > 1 and per_shard <= budget:
        return "sharded"
    over = f"{total:,} bytes ({total / 1e9:.3g} GB) decoded"
    if mode == "device" and shards > 1:
        over += f" ({per_shard:,} bytes per shard over {shards} devices)"
    raise CacheBudgetError(
        f"data.cache={mode}: the training images take {over}, over data.cache_budget_gb="
        f"{budget_gb:g} GB; raise the budget, select fewer examples or use data.cache=none"
    )


# =============================================================================
# The order
# =============================================================================


class EpochOrder:
    """Which selection positions each step draws (see the module docstring).

    `batch_size` is one update's examples (accum micro-batches). `batch(position)` for global
    step `position` is int64 [shards, batch_size // shards]: row s holds positions *within
    shard s* (0..m-1); `global_positions` maps them back, as [accum, batch_size // accum]
    (micro-batch k takes batch_size // accum // shards consecutive draws of each shard).
    """

    def __init__(self, n: int, batch_size: int, seed: int, shards: int = 1, accum: int = 1):
        if batch_size % (shards * accum):
            raise ValueError(
                f"batch size {batch_size} is not a multiple of {accum} micro-batches x "
                f"{shards} shards"
            )
        self.n, self.batch_size, self.seed, self.shards = n, batch_size, seed, shards
        self.accum = accum
        self.per_shard = n // shards  # m
        self.rows = batch_size // shards  # b
        self.steps_per_epoch = self.per_shard // self.rows
        if self.steps_per_epoch < 1:
            raise ValueError(f"{n} training examples, fewer than one batch of {batch_size}")
        self._epoch, self._orders = None, None

    def _epoch_orders(self, epoch: int) -> np.ndarray:
        if epoch != self._epoch:
            if self.shards == 1:
                orders = np.random.default_rng([self.seed, epoch]).permutation(self.n)[None]
            else:
                orders = np.stack(
                    [
                        np.random.default_rng([self.seed + s, epoch]).permutation(self.per_shard)
                        for s in range(self.shards)
                    ]
                )
            self._epoch, self._orders = epoch, orders
        return self._orders

    def batch(self, position: int) -> np.ndarray:
        epoch, i = divmod(position, self.steps_per_epoch)
        return self._epoch_orders(epoch)[:, i * self.rows : (i + 1) * self.rows]

    def arrange(self, rows: np.ndarray) -> np.ndarray:
        """Per-shard draws [L, accum * b] -> [accum, L * b]: each micro-batch shard-major."""
        count = len(rows)
        return rows.reshape(count, self.accum, -1).transpose(1, 0, 2).reshape(self.accum, -1)

    def global_positions(self, local: np.ndarray) -> np.ndarray:
        """Shard-local positions [shards, rows] -> selection positions [accum, B / accum]."""
        return self.arrange(local * self.shards + np.arange(self.shards)[:, None])

    def shard_positions(self, shards: Sequence[int]) -> np.ndarray:
        """Selection positions held by `shards`, [len(shards), m] (shard s: s, s+S, ...)."""
        return np.asarray(shards)[:, None] + self.shards * np.arange(self.per_shard)


def process_rows(rows: np.ndarray, process_index: int, process_count: int) -> np.ndarray:
    """Process p's part of a global batch [accum, B] (or [B]): its p-th of P consecutive equal
    blocks of every micro-batch, [accum, B / P] (or [B / P])."""
    if rows.shape[-1] % process_count:
        raise ValueError(
            f"batch of {rows.shape[-1]} is not a multiple of {process_count} processes"
        )
    local = rows.shape[-1] // process_count
    return rows[..., process_index * local : (process_index + 1) * local]


class _Resumable:
    order: EpochOrder
    position: int

    def __iter__(self):
        return self

    @property
    def steps_per_epoch(self) -> int:
        return self.order.steps_per_epoch

    def get_state(self) -> dict:
        o = self.order
        epoch, i = divmod(self.position, o.steps_per_epoch)
        return {
            "epoch": epoch,
            "position": i,
            "examples": o.n,
            "batch_size": o.batch_size,
            "seed": o.seed,
            "shards": o.shards,
        }

    def set_state(self, state: dict) -> None:
        o = self.order
        mine = {"examples": o.n, "batch_size": o.batch_size, "seed": o.seed, "shards": o.shards}
        other = {k: state.get(k) for k in mine}
        if other != mine:
            raise ValueError(f"data cache state {other} does not match this loader's {mine}")
        self.position = int(state["epoch"]) * o.steps_per_epoch + int(state["position"])


# =============================================================================
# host: numpy arrays, batches gathered on the host
# =============================================================================


class HostCache(_Resumable):
    """Batches gathered from numpy arrays on the host.

    Unsharded (the `host` cache), every process holds the whole selection and yields its
    rows of each global batch (`process_rows`). `sharded` (the E_V-frozen image embeddings,
    which each process computes for its own part of the selection), the arrays are this
    process's shard: shard p of P is positions p, p+P, ... of the selection, the order is
    EpochOrder's with one shard per process, and process p yields shard p's draws.
    `examples` may hold any fields (images, or embeddings), all of one length.
    """

    def __init__(
        self,
        examples: dict,
        batch_size: int,
        seed: int,
        process_index: int = 0,
        process_count: int = 1,
        accum: int = 1,
        *,
        sharded: bool = False,
    ):
        self.examples = examples
        local = len(next(iter(examples.values())))
        shards = process_count if sharded else 1
        self.order = EpochOrder(local * shards, batch_size, seed, shards, accum)
        self.process_index, self.process_count, self.sharded = process_index, process_count, sharded
        self.position = 0

    def __next__(self) -> dict[str, np.ndarray]:
        o = self.order
        local = o.batch(self.position)
        if self.sharded:  # this process's own shard: its draws are rows of its arrays
            rows = o.arrange(local[[self.process_index]])
        else:
            rows = process_rows(o.global_positions(local), self.process_index, self.process_count)
        # Flat, process-local: the trainer makes [accum, B / P] of it again.
        rows = rows.reshape(-1)
        self.position += 1
        return {k: v[rows] for k, v in self.examples.items()}

    def set_state(self, state: dict) -> None:
        if set(state) == {"position"}:
            # What the E_V-frozen path saved before its embeddings were a HostCache (its
            # own `CachedImages`, the same order): the number of steps drawn.
            self.position = int(state["position"])
            return
        super().set_state(state)


# =============================================================================
# device: arrays on the accelerators, batches gathered there
# =============================================================================


def _local_gather(data: dict, idx: jax.Array) -> dict:
    return {k: v[idx] for k, v in data.items()}


class DeviceCache(_Resumable):
    """Batches gathered on the devices from arrays placed there once.

    `examples` are this process's decoded rows: the whole selection when replicated, its own
    shards (shard-major, each `EpochOrder.shard_positions`) when sharded.
    """

    def __init__(
        self,
        examples: dict,
        n: int,
        batch_size: int,
        seed: int,
        mesh: Mesh,
        *,
        sharded: bool,
        data_axis: str | tuple[str, ...] = "data",
        accum: int = 1,
    ):
        shards = data_shards(mesh, data_axis) if sharded else 1
        self.order = EpochOrder(n, batch_size, seed, shards, accum)
        self.mesh, self.data_axis, self.sharded = mesh, data_axis, sharded
        self.position = 0
        # The trainer's batch sharding: [B] over the data axes, or [accum, B] split per row.
        batch_spec = P(data_axis) if accum == 1 else P(None, data_axis)
        self.batch_sharding = NamedSharding(mesh, batch_spec)
        self.local_shards = _local_shards(mesh, data_axis) if sharded else [0]
        spec = P(data_axis) if sharded else P()
        self.data = {k: self._place(v, NamedSharding(mesh, spec)) for k, v in examples.items()}
        self._gather = jax.jit(
            jax.shard_map(
                _local_gather, mesh=mesh, in_specs=(spec, batch_spec), out_specs=batch_spec
            )
        )

    def _place(self, local: np.ndarray, sharding: NamedSharding) -> jax.Array:
        o = self.order
        if not self.sharded:
            return jax.make_array_from_callback(local.shape, sharding, lambda i: local[i])
        first = self.local_shards[0] * o.per_shard
        shape = (o.shards * o.per_shard, *local.shape[1:])

        def block(index):
            rows = index[0]
            return local[rows.start - first : rows.stop - first]

        return jax.make_array_from_callback(shape, sharding, block)

    def local_indices(self, position: int) -> np.ndarray:
        """This process's int32 indices into the device arrays for global step `position`:
        [accum, B / P], or [B / P] without accumulation."""
        o = self.order
        local = o.batch(position)
        if self.sharded:
            # Each device indexes its own block of per_shard rows: shard-local positions.
            rows = o.arrange(local[self.local_shards])
        else:
            rows = process_rows(o.global_positions(local), jax.process_index(), jax.process_count())
        return (rows if o.accum > 1 else rows[0]).astype(np.int32)

    def __next__(self) -> dict[str, jax.Array]:
        o = self.order
        shape = (o.accum, o.batch_size // o.accum) if o.accum > 1 else (o.batch_size,)
        idx = jax.make_array_from_process_local_data(
            self.batch_sharding, self.local_indices(self.position), shape
        )
        self.position += 1
        return self._gather(self.data, idx)


def _axes(data_axis) -> tuple[str, ...]:
    return (data_axis,) if isinstance(data_axis, str) else tuple(data_axis)


def data_shards(mesh: Mesh, data_axis) -> int:
    """How many ways the batch (and a sharded cache) is split: the data axes' sizes' product."""
    return int(np.prod([mesh.shape[a] for a in _axes(data_axis)]))


def _local_shards(mesh: Mesh, data_axis) -> list[int]:
    """The data coordinates (row-major over the data axes, as P(axes) numbers them) of this
    process's devices; refuses a non-consecutive set."""
    dims = [mesh.axis_names.index(a) for a in _axes(data_axis)]
    sizes = [mesh.devices.shape[i] for i in dims]
    me = jax.process_index()
    coords = sorted(
        {
            int(np.ravel_multi_index([c[i] for i in dims], sizes))
            for c, d in np.ndenumerate(mesh.devices)
            if d.process_index == me
        }
    )
    if coords != list(range(coords[0], coords[0] + len(coords))):
        raise ValueError(f"process {me} holds data shards {coords}: not consecutive")
    return coords


# =============================================================================
# The step's batch, and construction
# =============================================================================


@functools.partial(jax.jit, static_argnames="use_heldout")
def _pair_mask(task_mask, task_seen, heldout, use_heldout: bool):
    mask = task_mask & task_seen
    return mask if use_heldout else mask & ~heldout[..., None]


def step_batch(batch: dict, *, use_heldout: bool = False) -> dict:
    """`train_step.device_batch` for either kind of batch; device arrays stay on the device."""
    if not isinstance(batch["image"], jax.Array):
        return train_step.device_batch(batch, use_heldout=use_heldout)
    optional = input_pipeline.MODE_FEATURES + input_pipeline.HEADING_FEATURES
    out = {k: batch[k] for k in (*train_step.PAIR_FIELDS, "image") if k not in optional}
    # The mixture and heading targets travel when the dataset has them (older ones do not).
    out.update({k: batch[k] for k in optional if k in batch})
    out["pair_mask"] = _pair_mask(
        batch["task_mask"], batch["task_seen"], batch["heldout"], use_heldout=bool(use_heldout)
    )
    return out


def make_cached_loader(
    data_dir,
    *,
    mode: str,
    batch_size: int,
    seed: int,
    budget_gb: float,
    heldout: bool | None = False,
    kitchens: Sequence[str] | None = None,
    example_filter: Callable[[dict[str, Any]], bool] | None = None,
    mesh: Mesh | None = None,
    data_axis: str | tuple[str, ...] = "data",
    accum: int = 1,
    threads: int = 8,
    process_index: int | None = None,
    process_count: int | None = None,
    say: Callable[[str], None] = lambda message: None,
) -> HostCache | DeviceCache:
    """The `host` or `device` cache of the selected examples (selection as the grain loader's).

    `batch_size` is global and counts one update: `accum` micro-batches (device batches are
    then [accum, B / accum, ...]; host batches stay flat, as the grain loader's). `data_axis`
    names the mesh axes the batch is split over (a tuple for several, as P(axes) takes them).
    Sizes are checked before any decode; `say` gets one line on what was placed where.
    """
    if mode not in ("host", "device"):
        raise ValueError(f"data.cache must be one of {MODES} here, got {mode!r}")
    indices = input_pipeline.select_examples(
        data_dir, heldout=heldout, kitchens=kitchens, example_filter=example_filter
    )
    if len(indices) < batch_size:
        raise ValueError(
            f"{len(indices)} selected training examples, fewer than one batch of {batch_size}"
        )
    total = len(indices) * example_bytes(data_dir)
    decode = functools.partial(
        input_pipeline.decode_examples, data_dir, features=features(data_dir), threads=threads
    )
    if mode == "host":
        placement(mode, total, budget_gb, 1)
        pi = jax.process_index() if process_index is None else process_index
        pc = jax.process_count() if process_count is None else process_count
        say(f"data.cache=host: {len(indices)} examples, {total / 1e9:.3g} GB in host memory")
        return HostCache(decode(indices), batch_size, seed, pi, pc, accum)
    mesh = mesh or Mesh(np.asarray(jax.devices()), _axes(data_axis))
    shards = data_shards(mesh, data_axis)
    where = placement(mode, total, budget_gb, shards)
    sharded = where == "sharded"
    if sharded:
        order = EpochOrder(len(indices), batch_size, seed, shards, accum)
        rows = indices[order.shard_positions(_local_shards(mesh, data_axis)).reshape(-1)]
    else:
        rows = indices
    say(f"data.cache=device: {len(indices)} examples, {total / 1e9:.3g} GB, {where}")
    return DeviceCache(
        decode(rows),
        len(indices),
        batch_size,
        seed,
        mesh,
        sharded=sharded,
        data_axis=data_axis,
        accum=accum,
    )


def from_config(
    config,
    *,
    mesh: Mesh | None = None,
    data_axis: str | tuple[str, ...] = "data",
    heldout: bool | None = False,
    say=print,
):
    """The cache `config.data.cache` asks for, or None for "none" (use the grain loader).

    One update's batch: train.batch_size x train.accum_steps examples."""
    mode = config.data.get("cache", "none")
    if mode not in MODES:
        raise ValueError(f"data.cache must be one of {MODES}, got {mode!r}")
    if mode == "none":
        return None
    accum = int(config.train.get("accum_steps", 1))
    return make_cached_loader(
        config.data.dir,
        mode=mode,
        batch_size=config.train.batch_size * accum,
        seed=config.seed,
        accum=accum,
        data_axis=data_axis,
        budget_gb=config.data.get("cache_budget_gb", 16.0),
        heldout=heldout,
        mesh=mesh,
        say=say,
        **Selection.from_config(config).loader_args(),
    )


__all__ = [
    "MODES",
    "FEATURES",
    "features",
    "CacheBudgetError",
    "EpochOrder",
    "HostCache",
    "DeviceCache",
    "example_bytes",
    "placement",
    "process_rows",
    "data_shards",
    "step_batch",
    "make_cached_loader",
    "from_config",
]
