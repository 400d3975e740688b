"""Model scale in the trainer: gradient accumulation, the (data, fsdp) mesh, checkpoints that
move between mesh shapes, and the default path left as it was.

The mesh tests run `python tests/test_scale.py meshes OUT` in a subprocess with 8 fake CPU
devices (XLA_FLAGS=--xla_force_host_platform_device_count=8) and compare with this process's
single device.
"""

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
import run_fixture
from tolerances import FORWARD, TRAINED, assert_close

from slapjax import checkpoints, sharding, train, train_step
from slapjax import config as cfg

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


MESHES = ((8, 1), (4, 2), (2, 4), (1, 8))
KINDS = {"trained": [], "frozen": ["model.train_vision=False"]}


def run(tfds_dir, workdir, *overrides, stop_after=None):
    c = run_fixture.smoke_config(tfds_dir, "train.epochs=1", *overrides)
    train.train_and_evaluate(c, str(workdir), stop_after=stop_after, progress=False)
    return run_fixture.losses(workdir)


def assert_trained_close(actual: dict, desired: dict):
    """Two programs' parameters after the same few Adam steps (`train_step.flatten` dicts).

    Within tolerances.TRAINED, except the attention key biases: their gradient is 0 in exact
    arithmetic (softmax is invariant to adding one number to a query's logits), and Adam
    normalises its rounding noise into steps of any sign, up to the learning rate (9e-4 at
    these steps) each: they are compared against that bound.
    """
    assert actual.keys() == desired.keys()
    for k in desired:
        if k.endswith("k_proj/bias"):
            np.testing.assert_allclose(actual[k], desired[k], atol=1e-4, err_msg=k)
        else:
            assert_close(actual[k], desired[k], ulps=TRAINED, err_msg=k)


# ----------------------------------------------------------------------- accumulation


def test_accumulating_four_micro_batches_is_one_batch_four_times_larger(tfds_dir, tmp_path):
    # 44 training images: one update of 32 either way.
    run(tfds_dir, tmp_path / "big", "train.batch_size=32")
    run(tfds_dir, tmp_path / "accum", "train.batch_size=8", "train.accum_steps=4")
    _, _, big = checkpoints.load_params(str(tmp_path / "big"))
    _, _, acc = checkpoints.load_params(str(tmp_path / "accum"))
    flat_big, flat_acc = train_step.flatten(big), train_step.flatten(acc)
    assert flat_big.keys() == flat_acc.keys()
    assert_trained_close(flat_acc, flat_big)
    assert_close(
        run_fixture.losses(tmp_path / "accum"), run_fixture.losses(tmp_path / "big"), ulps=FORWARD
    )


def test_accumulation_logs_the_losses_of_the_larger_batch(tfds_dir, tmp_path):
    big = run(tfds_dir, tmp_path / "big", "train.batch_size=8")
    acc = run(tfds_dir, tmp_path / "accum", "train.batch_size=4", "train.accum_steps=2")
    assert len(big) == len(acc) == 5  # updates counted, not micro-batches
    assert_close(acc, big, ulps=FORWARD)


# ----------------------------------------------------------- scanned towers, bf16, remat


def test_scanned_rematerialised_towers_train_as_the_unrolled_ones(tfds_dir, tmp_path):
    unrolled = run(tfds_dir, tmp_path / "unrolled", "train.batch_size=8", stop_after=3)
    scanned = run(
        tfds_dir,
        tmp_path / "scanned",
        "train.batch_size=8",
        "model.scan_layers=True",
        "model.remat=full",
        stop_after=3,
    )
    assert_close(scanned, unrolled, ulps=FORWARD)
    # A scanned run's folder reads back per layer (unstacked), like any other.
    _, clip_config, a = checkpoints.load_params(str(tmp_path / "scanned"))
    _, _, b = checkpoints.load_params(str(tmp_path / "unrolled"))
    assert not clip_config.scan_layers
    flat_a, flat_b = train_step.flatten(a), train_step.flatten(b)
    assert flat_a.keys() == flat_b.keys()
    assert_trained_close(flat_a, flat_b)


def test_bfloat16_computes_low_and_keeps_float32_parameters(tfds_dir, tmp_path):
    curve = run(tfds_dir, tmp_path, "train.batch_size=8", "model.dtype=bfloat16", stop_after=3)
    assert np.all(np.isfinite(curve))
    _, clip_config, params = checkpoints.load_params(str(tmp_path))
    assert clip_config.dtype == "bfloat16"
    assert {np.asarray(v).dtype for v in jax.tree.leaves(params)} == {np.dtype(np.float32)}


# ------------------------------------------------------------------------------- the rule


def test_fsdp_rule_takes_the_largest_divisible_axis_and_replicates_small_ones():
    P = jax.sharding.PartitionSpec
    assert sharding.fsdp_spec((12, 768, 3072), 4, 8) == P(None, None, "fsdp")
    assert sharding.fsdp_spec((12, 3072, 769), 4, 8) == P(None, "fsdp", None)
    assert sharding.fsdp_spec((7, 9), 4, 8, min_bytes=0) == P()  # nothing divides
    assert sharding.fsdp_spec((768,), 4, 8) == P()  # 3 KiB < 1 MiB: replicated
    assert sharding.fsdp_spec((768, 768), 4, 1) == P()  # fsdp=1: data parallel
    mesh = sharding.mesh_shape(cfg.load_experiment("base", None, []), 8)
    assert mesh == (8, 1)


# ------------------------------------------------------------------ meshes (subprocess)


def _shard_bytes(state, shardings):
    """(bytes one device holds, bytes of split leaves, bytes of replicated leaves), from each
    leaf's sharding (`shard_shape`: what each device's shard of it is)."""
    on_device, split, replicated = 0, 0, 0
    for leaf, s in zip(jax.tree.leaves(state), jax.tree.leaves(shardings), strict=True):
        itemsize = np.dtype(leaf.dtype).itemsize
        on_device += int(np.prod(s.shard_shape(leaf.shape))) * itemsize
        nbytes = int(np.prod(leaf.shape)) * itemsize
        if s.is_fully_replicated:
            replicated += nbytes
        else:
            split += nbytes
    return on_device, split, replicated


def worker_meshes(out_path, data):
    """In 8 fake devices, on the dataset `data`: 3 steps on each mesh, trained and frozen;
    memory on (1, 8); a step saved on (8, 1) restored on (2, 4)."""
    root = os.path.dirname(out_path)
    out = {"losses": {}}
    captured = {}
    real = sharding.state_shardings

    def capture(mesh, state, config):
        shardings = real(mesh, state, config)
        # Params and Adam's moments (frozen params and text tables follow the same rule).
        parts = lambda t: {"params": t.params, "opt_state": t.opt_state}  # noqa: E731
        captured["bytes"] = _shard_bytes(parts(state), parts(shardings))
        return shardings

    sharding.state_shardings = capture
    for name, extra in KINDS.items():
        for d, f in MESHES:
            workdir = os.path.join(root, f"{name}_{d}x{f}")
            mesh = [f"mesh.data={d}", f"mesh.fsdp={f}", "mesh.min_shard_bytes=0"]
            out["losses"][f"{name} {d}x{f}"] = run(data, workdir, *extra, *mesh, stop_after=3)
            if (d, f) == (1, 8):
                out[f"bytes {name}"] = captured["bytes"]
    # Saved on (8, 1) after 2 steps; the third step resumed on (2, 4).
    saved = os.path.join(root, "saved")
    run(data, saved, "mesh.data=8", "mesh.fsdp=1", stop_after=2)
    shutil.copytree(saved, os.path.join(root, "saved_1dev"))
    resumed = os.path.join(root, "resumed")
    shutil.copytree(saved, resumed)
    # A mesh change is resumable (checkpoints.RESUMABLE): recorded, not refused.
    out["resumed 2x4"] = run(data, resumed, "mesh.data=2", "mesh.fsdp=4", stop_after=1)
    # Params restored onto (2, 4) shardings are bit-identical to the saved ones.
    import orbax.checkpoint as ocp

    c = run_fixture.smoke_config(
        data, "train.epochs=1", "mesh.data=2", "mesh.fsdp=4", "mesh.min_shard_bytes=0"
    )
    mesh24 = sharding.make_mesh(c)
    _, _, saved_params = checkpoints.load_params(saved)
    mask = train_step.trainable_mask(saved_params, train_step.effective_rules(c))
    trained, _ = train_step.split_params(saved_params, mask)
    targets = jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
        trained,
        sharding.tree_shardings(mesh24, trained, 0),
    )
    mngr = ocp.CheckpointManager(os.path.join(saved, "checkpoints"))
    got = mngr.restore(2, args=ocp.args.Composite(params=ocp.args.StandardRestore(targets)))
    same = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), got["params"], trained)
    out["restored bit-identical"] = all(jax.tree.leaves(same))
    out["restored sharded"] = any(
        not x.sharding.is_fully_replicated for x in jax.tree.leaves(got["params"])
    )
    with open(out_path, "w") as f:
        json.dump(out, f)


@pytest.fixture(scope="module")
def eight_devices(tmp_path_factory, tfds_dir):
    root = tmp_path_factory.mktemp("eight")
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=8",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=REPO,  # this checkout's packages, whatever the environment installed
    )
    out = root / "out.json"
    res = subprocess.run(
        [sys.executable, __file__, "meshes", str(out), str(tfds_dir)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-4000:]
    return root, json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(KINDS))
def test_every_mesh_gives_the_one_device_losses(tfds_dir, tmp_path, eight_devices, kind):
    one = run(tfds_dir, tmp_path, *KINDS[kind], stop_after=3)
    for d, f in MESHES:
        assert_close(
            eight_devices[1]["losses"][f"{kind} {d}x{f}"], one, ulps=FORWARD, err_msg=f"{d}x{f}"
        )


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(KINDS))
def test_fsdp_8_holds_an_eighth_of_the_state_per_device(eight_devices, kind):
    on_device, sharded, replicated = eight_devices[1][f"bytes {kind}"]
    # The figure: device 0 holds on_device bytes of params + moments, at most
    # sharded / 8 + replicated (every leaf that divides by 8 is split, min_shard_bytes=0).
    assert sharded > 0
    assert on_device <= sharded / 8 + replicated
    print(f"{kind}: {on_device} B on one device of {sharded} B sharded + {replicated} B replicated")


@pytest.mark.slow
def test_a_step_saved_on_one_mesh_restores_on_others(tfds_dir, tmp_path, eight_devices):
    root, out = eight_devices
    assert out["restored bit-identical"] and out["restored sharded"]
    uninterrupted = out["losses"]["trained 8x1"]
    assert_close(out["resumed 2x4"][-1], uninterrupted[2], ulps=FORWARD)
    # ... and on one device (a subprocess: the run folder names the 8-device run's data).
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", PYTHONPATH=REPO)
    out_path = tmp_path / "one.json"
    args = [sys.executable, __file__, "resume", str(root / "saved_1dev"), str(out_path)]
    args.append(str(tfds_dir))
    res = subprocess.run(args, env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    resumed = json.loads(out_path.read_text())
    assert_close(resumed[-1], uninterrupted[2], ulps=FORWARD)


# ------------------------------------------------------------------- fsdp across hosts


def _train_cli(tfds_dir, workdir, devices, **env):
    """`python -m slapjax train --exp base` with a random `tiny` CLIP in a subprocess with
    `devices` fake CPU devices, the state split 8 ways over 'fsdp' (min_shard_bytes=0), the
    host cache's global batch order (which does not depend on the number of processes)."""
    sets = ["clip.require_init=false", "model.head_width=64", "train.batch_size=8"]
    sets += ["mesh.data=1", "mesh.fsdp=8", "mesh.min_shard_bytes=0", "data.cache=host"]
    args = [sys.executable, "-m", "slapjax", "train", "--exp", "base", "--workdir", workdir]
    args += ["--arg", f"runlocal,data={tfds_dir},clip_preset=tiny"]
    for s in sets:
        args += ["--set", s]
    env = dict(
        os.environ,
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAX_PLATFORMS="cpu",
        **env,
    )
    return subprocess.Popen(
        args, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _finish(proc):
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-4000:]


@pytest.mark.slow
def test_fsdp_across_two_hosts_trains_evaluates_and_saves_as_one_host(tfds_dir, tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    # Two processes with 4 devices each, every parameter split over all 8: no process can
    # read a parameter alone (evaluation gathers them; each scores half the held-out set).
    two = str(tmp_path / "two_hosts")
    job = dict(JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2")
    procs = [_train_cli(tfds_dir, two, 4, JAX_PROCESS_ID=str(i), **job) for i in range(2)]
    for proc in procs:
        _finish(proc)
    one = str(tmp_path / "one_host")
    _finish(_train_cli(tfds_dir, one, 8))
    got, want = run_fixture.metrics(two), run_fixture.metrics(one)
    assert [r["step"] for r in got] == [r["step"] for r in want]
    for g, w in zip(got, want, strict=True):
        for key in ("loss", "pairs", "eval/unseen_dF", "eval/seen_dF", "eval/seen_pairs"):
            if key in w:
                np.testing.assert_allclose(g[key], w[key], rtol=1e-5, err_msg=key)
    assert want[-1]["eval/seen_pairs"] > 0 and "eval/unseen_dF" in want[-1]
    # The step the two hosts saved together restores whole in one process: the norm of its
    # trained parameters is the one the hosts logged at that step, and every tensor is the
    # one-host run's up to Adam's amplification of summation-order noise in tiny gradients.
    config, _, params_two = checkpoints.load_params(two)
    _, _, params_one = checkpoints.load_params(one)
    mask = train_step.trainable_mask(params_two, train_step.effective_rules(config))
    trained, _ = train_step.split_params(params_two, mask)
    norm = np.sqrt(sum(np.sum(np.square(x, dtype=np.float64)) for x in jax.tree.leaves(trained)))
    logged = [r["param_norm"] for r in got if "param_norm" in r][-1]
    np.testing.assert_allclose(norm, logged, rtol=1e-6)
    assert jax.tree.structure(params_two) == jax.tree.structure(params_one)
    for a, b in zip(jax.tree.leaves(params_two), jax.tree.leaves(params_one), strict=True):
        np.testing.assert_allclose(a, b, atol=2e-4)


if __name__ == "__main__" and sys.argv[1:2] == ["meshes"]:
    worker_meshes(sys.argv[2], sys.argv[3])
if __name__ == "__main__" and sys.argv[1:2] == ["resume"]:
    data = sys.argv[4]
    # The default mesh (data=-1): the one device; mesh.data 8 -> -1 is recorded, not refused.
    with open(sys.argv[3], "w") as f:
        json.dump(run(data, sys.argv[2], stop_after=1), f)
