"""The device mesh and where each array of the train state lives.

    mesh = make_mesh(config)                       # Mesh(devices, ('data', 'fsdp'))
    state = jax.device_put(state, state_shardings(mesh, state, config))

`config.mesh.data` x `config.mesh.fsdp` devices (-1: the devices the other axis leaves). The
batch is split over both axes (`batch_sharding`). Every other array (trained and frozen
parameters, Adam's moments, the cached text tables) follows big_vision's fsdp rule
(big_vision/sharding.py, `fsdp`): it is split over 'fsdp' along its largest axis whose size
the fsdp axis divides, and replicated when it is small (under `mesh.min_shard_bytes`) or no
axis divides. With `mesh.fsdp=1` (the default) everything but the batch is replicated: plain
data parallelism, as the trainer always did.

The threshold: 1 MiB by default (big_vision uses 4 MiB). At ViT-B/32 and ViT-L/14 every weight
matrix is above it (ViT-B's 768 x 768 attention kernels are 2.25 MiB, which 4 MiB would leave
whole on every device), and what stays replicated (biases, LayerNorm scales, class and
position embeddings, counters: each under 1 MiB) is under 1% of the parameter bytes; an
all-gather of a few kilobytes costs more in latency than it saves in memory.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")  # the batch dimension is split over the whole mesh
MIN_SHARD_BYTES = 2**20


class MeshError(ValueError):
    """`config.mesh` does not fit the devices."""


def mesh_shape(config, n_devices: int) -> tuple[int, int]:
    """(data, fsdp) from `config.mesh` (absent: (-1, 1)), with one -1 filled in."""
    mesh = config.get("mesh") or {}
    data, fsdp = int(mesh.get("data", -1)), int(mesh.get("fsdp", 1))
    if data == -1 and fsdp == -1:
        raise MeshError("config.mesh: only one of data, fsdp may be -1")
    if data == -1:
        data = n_devices // fsdp if fsdp > 0 and n_devices % fsdp == 0 else 0
    elif fsdp == -1:
        fsdp = n_devices // data if data > 0 and n_devices % data == 0 else 0
    if data < 1 or fsdp < 1 or data * fsdp != n_devices:
        raise MeshError(
            f"config.mesh: data={mesh.get('data', -1)} x fsdp={mesh.get('fsdp', 1)} does not "
            f"make the {n_devices} devices (-1 takes the devices the other axis leaves)"
        )
    return data, fsdp


def make_mesh(config, devices=None) -> Mesh:
    """Mesh(devices, ('data', 'fsdp')) of `config.mesh`'s shape over `devices` (all)."""
    devices = np.asarray(jax.devices() if devices is None else devices)
    shape = mesh_shape(config, devices.size)
    return Mesh(devices.reshape(shape), AXES)


def min_shard_bytes(config) -> int:
    mesh = config.get("mesh") or {}
    return int(mesh.get("min_shard_bytes", MIN_SHARD_BYTES))


def fsdp_spec(shape, itemsize: int, fsdp: int, min_bytes: int = MIN_SHARD_BYTES) -> P:
    """The fsdp rule for one array: 'fsdp' on its largest axis divisible by `fsdp` (the first
    of equal ones), or replicated (P()) when small, indivisible or `fsdp` is 1."""
    shape = tuple(shape)
    if fsdp == 1 or not shape or int(np.prod(shape)) * itemsize < max(min_bytes, 1):
        return P()
    for axis in sorted(range(len(shape)), key=lambda i: (-shape[i], i)):
        if shape[axis] % fsdp == 0:
            return P(*(["fsdp" if i == axis else None for i in range(len(shape))]))
    return P()


def tree_shardings(mesh: Mesh, tree, min_bytes: int = MIN_SHARD_BYTES):
    """A NamedSharding per leaf of `tree` (arrays or ShapeDtypeStructs) by `fsdp_spec`."""
    fsdp = mesh.shape["fsdp"]

    def one(x):
        itemsize = np.dtype(x.dtype).itemsize
        return NamedSharding(mesh, fsdp_spec(np.shape(x), itemsize, fsdp, min_bytes))

    return jax.tree.map(one, tree)


def state_shardings(mesh: Mesh, state, config):
    """Shardings of every leaf of the train state (params, frozen, moments, text tables)."""
    return tree_shardings(mesh, state, min_shard_bytes(config))


def batch_sharding(mesh: Mesh, accum_steps: int = 1) -> NamedSharding:
    """The batch split over the whole mesh on its example axis ([N, B, ...] with accumulation:
    each micro-batch is split over every device)."""
    if accum_steps == 1:
        return NamedSharding(mesh, P(BATCH_AXES))
    return NamedSharding(mesh, P(None, BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def host_copy(mesh: Mesh, tree):
    """`tree` as numpy arrays, whole, on every process (for evaluation on the host).

    On one host every array is fully addressable and this is `jax.device_get`. With 'fsdp'
    spanning hosts a parameter's shards live in several processes, which no process can read
    alone: such leaves are first replicated by one jitted copy that every process runs (as
    every process runs the training loop).
    """
    if any(isinstance(x, jax.Array) and not x.is_fully_addressable for x in jax.tree.leaves(tree)):
        tree = jax.jit(lambda t: t, out_shardings=replicated(mesh))(tree)
    return jax.device_get(tree)
