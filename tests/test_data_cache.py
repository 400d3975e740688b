"""data.cache: host and device caches, their order, state, sharding and budget."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from slapjax import data_cache as dc
from slapjax import input_pipeline as ip
from slapjax import train_step

ONE = dict(process_index=0, process_count=1)
BIG = 1.0  # GB: the fixture's 48 examples of 32 px take about 0.15 MB
SHARD = 5e-5  # GB: too small for one copy, enough for a quarter or an eighth


def loader(tfds_dir, mode, batch_size=8, seed=3, heldout=False, **kw):
    extra = ONE if mode == "host" else {}
    return dc.make_cached_loader(
        tfds_dir,
        mode=mode,
        batch_size=batch_size,
        seed=seed,
        budget_gb=kw.pop("budget_gb", BIG),
        heldout=heldout,
        **extra,
        **kw,
    )


def take(it, n, key="example_index"):
    return [np.asarray(next(it)[key]) for _ in range(n)]


def expected_epoch(indices, batch_size, seed, epoch):
    """The cache's rule: the (seed, epoch) permutation, remainder dropped."""
    order = np.random.default_rng([seed, epoch]).permutation(len(indices))
    steps = len(indices) // batch_size
    return indices[order[: steps * batch_size]].reshape(steps, batch_size)


@pytest.mark.parametrize("mode", ["host", "device"])
def test_each_epoch_once_in_its_permutation(tfds_dir, mode):
    indices = ip.select_examples(tfds_dir, heldout=False)  # the grain train loader's selection
    it = loader(tfds_dir, mode)
    steps = it.steps_per_epoch
    assert steps == len(indices) // 8
    for epoch in range(2):
        got = np.stack(take(it, steps))
        np.testing.assert_array_equal(got, expected_epoch(indices, 8, 3, epoch))
        assert len(set(got.ravel())) == got.size


@pytest.mark.parametrize("mode", ["host", "device"])
def test_features_are_the_grain_loaders(tfds_dir, mode):
    rows = next(iter(ip.make_eval_loader(tfds_dir, batch_size=64, **ONE)))
    by_index = {int(j): i for i, j in enumerate(rows["example_index"]) if rows["valid"][i]}
    batch = next(loader(tfds_dir, mode, heldout=None))
    assert set(batch) == set(dc.features(tfds_dir)) == {*dc.FEATURES, *ip.MODE_FEATURES}
    at = [by_index[int(j)] for j in np.asarray(batch["example_index"])]
    for key in dc.features(tfds_dir):
        np.testing.assert_array_equal(np.asarray(batch[key]), rows[key][at], err_msg=key)
    host = {k: np.asarray(v) for k, v in batch.items()}
    for use_heldout in (False, True):
        want = train_step.device_batch(host, use_heldout=use_heldout)
        got = dc.step_batch(batch, use_heldout=use_heldout)
        assert set(got) == set(want)
        for key in want:
            np.testing.assert_array_equal(np.asarray(got[key]), want[key], err_msg=key)


@pytest.mark.parametrize("mode", ["host", "device"])
def test_state_restores_mid_epoch(tfds_dir, mode):
    it = loader(tfds_dir, mode, seed=5)
    take(it, it.steps_per_epoch + 2)  # into the second epoch
    state = json.loads(json.dumps(it.get_state()))  # as a checkpoint's JSON item holds it
    assert state["epoch"] == 1 and state["position"] == 2
    want = take(it, it.steps_per_epoch)  # across the next epoch boundary too
    resumed = loader(tfds_dir, mode, seed=5)
    resumed.set_state(state)
    for w, g in zip(want, take(resumed, len(want)), strict=True):
        np.testing.assert_array_equal(g, w)
    other = loader(tfds_dir, mode, seed=6)
    with pytest.raises(ValueError, match="does not match"):
        other.set_state(state)


def test_budget_overflow_fails_before_decoding(tfds_dir, monkeypatch):
    def no_decode(*args, **kwargs):
        raise AssertionError("decoded before the size check")

    monkeypatch.setattr(ip, "decode_examples", no_decode)
    n = len(ip.select_examples(tfds_dir, heldout=False))
    total = n * dc.example_bytes(tfds_dir)
    for mode in ("host", "device"):
        with pytest.raises(dc.CacheBudgetError) as e:
            loader(tfds_dir, mode, budget_gb=1e-5)
        message = str(e.value)
        assert f"{total:,} bytes" in message and "cache_budget_gb=1e-05" in message
        assert "\n" not in message


def test_process_rows_split_the_global_batch(tfds_dir):
    one = loader(tfds_dir, "host")
    two = [
        dc.make_cached_loader(
            tfds_dir, mode="host", batch_size=8, seed=3, budget_gb=BIG, process_index=p,
            process_count=2,
        )
        for p in range(2)
    ]  # fmt: skip
    for _ in range(one.steps_per_epoch + 1):
        halves = [next(t)["example_index"] for t in two]
        np.testing.assert_array_equal(np.concatenate(halves), next(one)["example_index"])


def cached_images_rule(n, batch_size, seed, steps):
    """The E_V-frozen path's order before its embeddings were a HostCache (train.CachedImages,
    per process, with the process index added to the seed): step i of epoch e takes rows
    i*B..(i+1)*B-1 of `default_rng([seed, e]).permutation(n)`."""
    per_epoch = n // batch_size
    out = []
    for position in range(steps):
        epoch, i = divmod(position, per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(n)
        out.append(order[i * batch_size : (i + 1) * batch_size])
    return out


@pytest.mark.parametrize("processes, accum", [(1, 1), (1, 2), (2, 1), (2, 2)])
def test_sharded_host_cache_keeps_the_frozen_paths_order(processes, accum):
    """Each process its own rows (as the eval loader reads them), each its own permutation."""
    n, batch = 29, 8  # per process; the global batch of one update
    for p in range(processes):
        rows = {"row": np.arange(n) * 10 + p, "emb": np.arange(2 * n, dtype=np.float32)[::2]}
        cache = dc.HostCache(rows, batch, 4, p, processes, accum, sharded=True)
        assert cache.steps_per_epoch == n // (batch // processes)
        steps = 2 * cache.steps_per_epoch + 1  # across two epoch boundaries
        want = cached_images_rule(n, batch // processes, 4 + p, steps)
        for w in want:
            got = next(cache)
            np.testing.assert_array_equal(got["row"], w * 10 + p)
            np.testing.assert_array_equal(got["emb"], rows["emb"][w])
        state = cache.get_state()  # one state for every process: the global order's
        assert state["seed"] == 4 and state["shards"] == processes
        assert state["examples"] == n * processes and state["batch_size"] == batch


def test_a_saved_cached_images_position_resumes_a_sharded_host_cache():
    rows = {"row": np.arange(21)}
    whole = dc.HostCache(rows, 4, 1, sharded=True)
    take(whole, 7, "row")
    resumed = dc.HostCache(rows, 4, 1, sharded=True)
    resumed.set_state({"position": 7})  # what train.CachedImages saved: the steps drawn
    np.testing.assert_array_equal(next(resumed)["row"], next(whole)["row"])
    assert resumed.get_state() == whole.get_state()


def test_sharded_order_draws_each_shard_from_its_own_permutation():
    order = dc.EpochOrder(n=37, batch_size=8, seed=2, shards=4)
    assert (order.per_shard, order.rows, order.steps_per_epoch) == (9, 2, 4)
    held = order.shard_positions(range(4))
    for epoch in range(2):
        drawn = [order.batch(epoch * 4 + i) for i in range(4)]
        for s in range(4):
            perm = np.random.default_rng([2 + s, epoch]).permutation(9)
            np.testing.assert_array_equal(np.concatenate([d[s] for d in drawn]), perm[:8])
            rows = np.stack([order.global_positions(d)[0] for d in drawn])[:, 2 * s : 2 * s + 2]
            assert set(rows.ravel()) <= set(held[s])  # device s reads only its shard


# Runs in a subprocess with fake devices (and a jax.distributed job for two processes); prints
# this process's rows of each step: its addressable blocks of example_index, in order.
WORKER = """
import json, os, sys
import jax, numpy as np
from jax.sharding import Mesh
if os.environ.get("JAX_NUM_PROCESSES"):
    jax.distributed.initialize(os.environ["JAX_COORDINATOR_ADDRESS"],
                               int(os.environ["JAX_NUM_PROCESSES"]),
                               int(os.environ["JAX_PROCESS_ID"]))
from slapjax import data_cache as dc
tfds, budget, shape = sys.argv[1], float(sys.argv[2]), tuple(json.loads(sys.argv[3]))
axes, accum = tuple(json.loads(sys.argv[4])), int(sys.argv[5])
names = ("data", "fsdp")[: len(shape)]
mesh = Mesh(np.asarray(jax.devices()).reshape(shape), names)
it = dc.make_cached_loader(tfds, mode="device", batch_size=8 * accum, seed=3, budget_gb=budget,
                           heldout=None, mesh=mesh, data_axis=axes, accum=accum)
steps = []
for _ in range(2 * it.steps_per_epoch):
    b = next(it)["example_index"]
    if jax.process_count() == 1:
        steps.append(np.asarray(b).tolist())
        continue
    blocks = {s.index[0].start or 0: np.asarray(s.data) for s in b.addressable_shards}
    steps.append(np.concatenate([blocks[k] for k in sorted(blocks)]).tolist())
print(json.dumps({"sharded": it.sharded, "steps": steps, "local": it.local_shards}))
"""


def _spawn(tfds_dir, budget, shape, devices, axes=("data",), accum=1, **env):
    env = {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
        "JAX_PLATFORMS": "cpu",
        **env,
    }
    args = [sys.executable, "-c", WORKER, str(tfds_dir), str(budget), json.dumps(shape)]
    args += [json.dumps(list(axes)), str(accum)]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _result(proc) -> dict:
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err.decode()[-3000:]
    return json.loads(out.decode().strip().splitlines()[-1])


def _expected(tfds_dir, shards, steps, accum=1):
    indices = ip.select_examples(tfds_dir)
    order = dc.EpochOrder(len(indices), 8 * accum, 3, shards, accum)
    batches = [indices[order.global_positions(order.batch(i))] for i in range(steps)]
    return [b if accum > 1 else b[0] for b in batches]


@pytest.mark.parametrize(
    "budget, shape, shards",
    [(BIG, [8], 1), (SHARD, [8], 8), (SHARD, [4, 2], 4)],
    ids=["replicated", "sharded", "sharded-2d"],
)
def test_eight_devices(tfds_dir, budget, shape, shards):
    got = _result(_spawn(tfds_dir, budget, shape, 8))
    assert got["sharded"] == (shards > 1)
    want = _expected(tfds_dir, shards, len(got["steps"]))
    np.testing.assert_array_equal(np.array(got["steps"]), np.array(want))
    if shards > 1:  # device s's rows come from selection positions s, s + S, ...
        position = {int(j): i for i, j in enumerate(ip.select_examples(tfds_dir))}
        for step in got["steps"]:
            blocks = np.array([position[j] for j in step]).reshape(shards, -1)
            assert (blocks % shards == np.arange(shards)[:, None]).all()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("budget, shards", [(BIG, 1), (SHARD, 4)], ids=["replicated", "sharded"])
def test_two_processes_each_their_half(tfds_dir, budget, shards):
    env = dict(JAX_COORDINATOR_ADDRESS=f"localhost:{_free_port()}", JAX_NUM_PROCESSES="2")
    procs = [_spawn(tfds_dir, budget, [4], 2, JAX_PROCESS_ID=str(p), **env) for p in range(2)]
    got = [_result(p) for p in procs]
    want = _expected(tfds_dir, shards, len(got[0]["steps"]))
    for p, result in enumerate(got):
        if shards > 1:
            assert result["local"] == [2 * p, 2 * p + 1]  # its own consecutive shards
        for step, w in zip(result["steps"], want, strict=True):
            np.testing.assert_array_equal(step, dc.process_rows(w, p, 2))
    assert jax.process_count() == 1  # this process never joined the job


@pytest.mark.parametrize("budget, shards", [(BIG, 1), (SHARD, 8)], ids=["replicated", "sharded"])
def test_batch_over_two_mesh_axes_with_accumulation(tfds_dir, budget, shards):
    """The trainer's ('data', 'fsdp') mesh: the batch split over both axes, [accum, B] batches."""
    got = _result(_spawn(tfds_dir, budget, [4, 2], 8, axes=("data", "fsdp"), accum=2))
    want = _expected(tfds_dir, shards, len(got["steps"]), accum=2)
    np.testing.assert_array_equal(np.array(got["steps"]), np.array(want))
    flat = np.array(got["steps"]).reshape(len(want), -1)
    if shards == 1:  # consecutive micro-batches of the one-shard permutation, as shard() makes
        indices = ip.select_examples(tfds_dir)
        epoch = expected_epoch(indices, 16, 3, 0)
        np.testing.assert_array_equal(flat[: len(epoch)], epoch)
    assert all(len(set(row)) == len(row) for row in flat)


def test_accumulated_host_batches_are_the_device_ones_flattened(tfds_dir):
    host = loader(tfds_dir, "host", batch_size=16, accum=2)
    device = loader(tfds_dir, "device", batch_size=16, accum=2)
    for _ in range(host.steps_per_epoch + 1):
        d = next(device)
        assert d["image"].shape[:2] == (2, 8)
        np.testing.assert_array_equal(next(host)["example_index"], np.ravel(d["example_index"]))
        mask = dc.step_batch(d)["pair_mask"]
        assert mask.shape == d["task_mask"].shape
