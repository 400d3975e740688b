"""`prepare --jobs` and `--shard`, and `build` over several prepared folders.

Six small takes (the reader fixture's two, copied into three captures) with a
warning (take 1's trajectory stops early) and two failures (a corrupt video, a
missing trajectory): `--jobs 2` writes the same bytes and prints the same lines
as the serial run; two shards prepared apart and built together give the
serial build's dataset, example for example; bad flags give one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import egoexo_fixture as fx
import numpy as np
import pytest
import tensorflow_datasets as tfds

from data_pipeline import builder, prepare
from data_pipeline import egoexo_layout as layout
from data_pipeline import egoexo_writer as writer
from data_pipeline.take_to_scene import PrepareOptions
from slapjax.input_pipeline import TASK_TABLE

TAKES = [f"fixt_k{c}_{i}" for c in (1, 2, 3) for i in (1, 2)]  # takes.json order
WARNS, CORRUPT, NO_TRAJECTORY = "fixt_k1_1", "fixt_k1_2", "fixt_k3_1"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("parallel")
    truths = fx.truths()
    specs = [
        dataclasses.replace(
            truth.spec,
            take_name=f"fixt_k{c}_{i}",
            take_uid=f"00000000-0000-4000-8000-0000000000{c}{i}",
            physical_setting_uid=c,
        )
        for c in (1, 2, 3)
        for i, truth in enumerate(truths, 1)
    ]
    root = tmp / "root"
    writer.write_dataset(root, specs, rephrasings=fx.REPHRASINGS)
    trajectory = root / "takes" / WARNS / layout.TRAJECTORY_CSV
    lines = trajectory.read_text().splitlines()
    trajectory.write_text("\n".join(lines[: -int(fx.TRAJ_RATE_HZ * 1.3)]) + "\n")
    video = next((root / "takes" / CORRUPT / "frame_aligned_videos").glob("*.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    (root / "takes" / NO_TRAJECTORY / layout.TRAJECTORY_CSV).unlink()
    return root


def _sha256s(folder) -> dict[str, str]:
    """Every path under `folder` -> "dir" or the sha256 of its bytes."""
    return {
        str(p.relative_to(folder)): (
            "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
        )
        for p in sorted(folder.rglob("*"))
    }


def test_jobs_give_the_serial_bytes_and_lines(root, tmp_path, capsys):
    rc, out, err = fx.run_prepare(root, tmp_path / "serial", capsys)
    # The fixture is what it says: one warning, two failures, the rest prepared.
    assert rc == 1 and f"prepared 4 of 6 selected takes into {tmp_path / 'serial'}" in out
    assert [line.split(":")[1].strip() for line in err.splitlines()] == [
        WARNS,
        CORRUPT,
        NO_TRAJECTORY,
    ]
    assert err.splitlines()[0].startswith("warning:")
    rc2, out2, err2 = fx.run_prepare(root, tmp_path / "jobs", capsys, "--jobs", "2")
    out2 = out2.replace(str(tmp_path / "jobs"), str(tmp_path / "serial"))
    assert (rc2, out2, err2) == (rc, out, err)
    assert _sha256s(tmp_path / "jobs") == _sha256s(tmp_path / "serial")
    assert sorted(p.name for p in (tmp_path / "jobs" / "scenes").iterdir()) == sorted(
        set(TAKES) - {CORRUPT, NO_TRAJECTORY}
    )


def test_all_takes_failing_in_workers_leave_no_folder(root, tmp_path, capsys):
    rc, out, err = fx.run_prepare(
        root, tmp_path / "a" / "b", capsys, "--jobs", "2", "--takes", CORRUPT, NO_TRAJECTORY
    )
    assert rc == 1 and len(err.splitlines()) == 2
    assert not (tmp_path / "a").exists()


def _info(path) -> dict:
    """dataset_info.json without the array_record's size (its bytes vary between builds)."""
    info = json.loads((path / "dataset_info.json").read_text())
    for split in info["splits"]:
        split.pop("numBytes")
    return info


def _examples(path) -> list[dict]:
    source = tfds.builder_from_directory(str(path)).as_data_source(split="train")
    return [source[i] for i in range(len(source))]


def test_shards_built_together_equal_the_serial_build(root, tmp_path, capsys):
    serial = tmp_path / "serial"
    prepare.prepare(root, serial, PrepareOptions(min_still_frames=5))
    shards = [tmp_path / f"shard{i}" for i in (1, 2)]
    summaries = [  # the second shard with two jobs: the flags go together
        prepare.prepare(root, shard, PrepareOptions(min_still_frames=5, shard=(i, 2), jobs=i))
        for i, shard in enumerate(shards, 1)
    ]
    capsys.readouterr()
    # Every other take, in takes.json order, each prepared or failed in exactly one shard.
    assert [sorted(s.prepared + s.failed) for s in summaries] == [TAKES[0::2], TAKES[1::2]]
    assert summaries[0].lines()[0].startswith("prepared 2 of 3 selected takes (shard 1/2) into")
    assert {**_sha256s(shards[0]), **_sha256s(shards[1])} == _sha256s(serial)

    one = builder.build(serial, tmp_path / "tfds_serial")
    rc = builder.main(["--data", *map(str, shards), "--out", str(tmp_path / "tfds_union")])
    assert rc == 0
    union = tmp_path / "tfds_union" / one.relative_to(tmp_path / "tfds_serial")
    for name in (TASK_TABLE, "metadata.json", "features.json"):
        assert (union / name).read_bytes() == (one / name).read_bytes(), name
    assert _info(union) == _info(one)
    a, b = _examples(one), _examples(union)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def test_build_rejects_a_take_in_two_folders(root, tmp_path, capsys):
    for shard in ("a", "b"):
        prepare.prepare(root, tmp_path / shard, PrepareOptions(min_still_frames=5, shard=(2, 2)))
    capsys.readouterr()
    data = [str(tmp_path / "a"), "--data", str(tmp_path / "b")]
    assert builder.main(["--data", *data, "--out", str(tmp_path / "tfds")]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[0] == (
        f"error: fixt_k2_2: prepared in both {tmp_path / 'a' / 'scenes'} and "
        f"{tmp_path / 'b' / 'scenes'}; build each take from one folder"
    )
    assert err[-1] == "build failed: 2 problem(s); nothing written"
    assert not (tmp_path / "tfds").exists()
    # Several folders need --out.
    assert builder.main(["--data", *data]) == 1
    [line] = capsys.readouterr().err.splitlines()
    assert line == "error: 2 DATA_DIRs given: pass the TFDS folder to write (--out)"


@pytest.mark.parametrize(
    "flags, line",
    [
        (["--shard", "3/2"], "error: --shard 3/2: need 1 <= i <= n"),
        (["--shard", "0/2"], "error: --shard 0/2: need 1 <= i <= n"),
        (["--shard", "two"], "error: --shard must look like i/n (e.g. 1/4), got 'two'"),
        (["--jobs", "0"], "error: --jobs must be a positive integer, got 0"),
    ],
)
def test_bad_flags_give_one_line(root, tmp_path, capsys, flags, line):
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys, *flags)
    assert (rc, out, err.splitlines()) == (2, "", [line])
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="--jobs"):
        prepare.prepare(root, tmp_path / "out", PrepareOptions(jobs=-1))
