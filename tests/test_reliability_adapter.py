"""The online adapter's checkpoint (adapter.npz) and `adapt`'s output folder.

Every damaged form of adapter.npz (truncated, empty, random bytes, another archive, a field
missing) is one line naming the file; `adapt --resume` without a usable checkpoint says how
to start over; a second `adapt` on one --out stops in one line. The world (generated takes,
their dataset and a random tiny run) is conftest's `online_world`.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pytest
from online_fixture import MIN_STILL, STRIDE, TAKES, small

from slapjax import lock
from slapjax.online import Adapter, checkpoint


@pytest.fixture(scope="module")
def world(online_world):
    return online_world


@pytest.fixture(scope="module")
def saved(world, tmp_path_factory):
    """A real adapter.npz of the world's run, and its bytes."""
    path = tmp_path_factory.mktemp("adapter") / "adapter.npz"
    with Adapter(world["run"], small()) as adapter:
        checkpoint.save(adapter, path)
    return path, path.read_bytes()


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def damaged_forms(good: bytes) -> dict[str, bytes]:
    with np.load(io.BytesIO(good)) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())
    no_step = {k: v for k, v in meta.items() if k != "step"}
    return {
        "truncated": good[: len(good) // 3],
        "cut_at_the_end": good[:-10],
        "empty": b"",
        "random": np.random.default_rng(0).bytes(4096),
        "pickle_header": b"\x80\x04\x95" + bytes(64),
        "wrong_keys": npz_bytes(weights=np.zeros(3)),
        "meta_not_json": npz_bytes(**{**arrays, "meta": np.frombuffer(b"{not", np.uint8)}),
        "meta_missing_a_field": npz_bytes(
            **{**arrays, "meta": np.frombuffer(json.dumps(no_step).encode(), np.uint8)}
        ),
        "no_text_stream": npz_bytes(**{k: v for k, v in arrays.items() if k != "text_stream"}),
        "a_single_array": _npy(np.zeros(4)),
    }


def _npy(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def test_every_damaged_checkpoint_is_one_line_naming_the_file(world, saved, tmp_path):
    _, good = saved
    with Adapter(world["run"], small()) as adapter:
        before = [np.asarray(x) for x in _leaves(adapter)]
        for name, data in damaged_forms(good).items():
            path = tmp_path / f"{name}.npz"
            path.write_bytes(data)
            with pytest.raises(checkpoint.CheckpointError) as info:
                checkpoint.restore(adapter, path)
            message = str(info.value)
            assert "\n" not in message and message.startswith(f"{path}: "), (name, message)
        missing = tmp_path / "missing.npz"
        with pytest.raises(checkpoint.CheckpointError, match=f"^{missing}: "):
            checkpoint.restore(adapter, missing)
        # Refused, the adapter is as it was; the good file still loads.
        for a, b in zip(before, _leaves(adapter), strict=True):
            np.testing.assert_array_equal(a, np.asarray(b))
        good_path = tmp_path / "good.npz"
        good_path.write_bytes(good)
        assert checkpoint.restore(adapter, good_path)["format"] == checkpoint.FORMAT


def _leaves(adapter):
    import jax

    return jax.tree.leaves(adapter.trainable_params())


def lines(capsys) -> list[str]:
    """The `error:` lines of stderr, which holds no traceback (the fixture's run, written
    without checksums, is said to load unverified)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]
    return [x for x in err.splitlines() if x.startswith("error:")]


def _adapt_argv(world, out):
    return [
        "--workdir",
        str(world["run"].workdir),
        "--take",
        TAKES[0],
        "--out",
        str(out),
        "--root",
        str(world["raw"]),
        "--speed",
        "max",
        "--arg",
        "steps=3,final_steps=2,batch=4,replay_size=16",
        "--set",
        f"online.min_still_frames={MIN_STILL}",
        "--set",
        f"online.frame_stride={STRIDE}",
    ]


def test_resume_without_a_usable_checkpoint_says_how_to_start_over(
    world,
    saved,
    tmp_path,
    capsys,
):
    from experiments.orchestrate import adapt

    out = tmp_path / "out"
    argv = [*_adapt_argv(world, out), "--resume"]
    assert adapt.main(argv) == 2
    err = lines(capsys)
    assert len(err) == 1 and "no adapter checkpoint" in err[0], err
    assert "run without --resume" in err[0]
    assert not out.exists()  # refused before any work
    state = out / adapt.STATE
    out.mkdir()
    state.write_bytes(saved[1][:100])  # truncated
    assert adapt.main(argv) == 2
    err = lines(capsys)
    assert len(err) == 1 and err[0].startswith(f"error: {state}: "), err
    assert "run without --resume" in err[0]
    assert state.read_bytes() == saved[1][:100]  # left for the user to look at
    assert not (out / lock.LOCK).exists()


def test_a_second_adapt_on_one_out_folder_stops_in_one_line(world, tmp_path, capsys):
    from experiments.orchestrate import adapt

    out = tmp_path / "out"
    with lock.RunLock(out, "another adapt"):
        assert adapt.main(_adapt_argv(world, out)) == 2
    err = lines(capsys)
    assert len(err) == 1 and "in use by another writer" in err[0], err
    assert f"pid {os.getpid()}" in err[0]
    assert sorted(p.name for p in out.iterdir()) == []  # nothing written
