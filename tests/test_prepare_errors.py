"""`prepare` on bad input: one clear line per problem, other takes still prepared,
a summary, a non-zero exit, and never a partial scene left behind."""

from __future__ import annotations

import json

import egoexo_fixture as fx
import pytest

from data_pipeline import egoexo_layout as layout
from data_pipeline import take_to_scene

TAKE1, TAKE2 = "fixt_k1_1", "fixt_k1_2"


@pytest.fixture
def root(egoexo_copy):
    return egoexo_copy


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error:")]


def _scenes(out) -> list[str]:
    """Every entry under scenes/, temporary folders included."""
    d = out / "scenes"
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


def _truncate(path, keep=0.4):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _nan_pose(path):
    lines = path.read_text().splitlines()
    cols = lines[10].split(",")
    cols[layout.CLOSED_LOOP_COLUMNS.index("ty_world_device")] = "nan"
    lines[10] = ",".join(cols)
    path.write_text("\n".join(lines) + "\n")


def _shift_trajectory_clock(path, seconds=-1000.0):
    """Poses exist, but none at the video's device times."""
    lines = path.read_text().splitlines()
    k = layout.CLOSED_LOOP_COLUMNS.index("tracking_timestamp_us")
    out = [lines[0]]
    for line in lines[1:]:
        cols = line.split(",")
        cols[k] = str(int(cols[k]) + int(seconds * 1e6))
        out.append(",".join(cols))
    path.write_text("\n".join(out) + "\n")


VIDEO = f"takes/{TAKE1}/frame_aligned_videos/aria02_214-1.mp4"
TRAJECTORY = f"takes/{TAKE1}/{layout.TRAJECTORY_CSV}"
CALIBRATION = f"takes/{TAKE1}/{layout.ONLINE_CALIBRATION}"

# (id, file of take 1 to break, how, words the error line must contain)
BREAKAGES = [
    ("missing-video", VIDEO, lambda p: p.unlink(), "file not found"),
    ("corrupt-video", VIDEO, _truncate, "corrupt"),
    ("garbage-video", VIDEO, lambda p: p.write_bytes(b"\x00not a video" * 100), "corrupt"),
    ("missing-trajectory", TRAJECTORY, lambda p: p.unlink(), "file not found"),
    ("unreadable-trajectory", TRAJECTORY, lambda p: p.write_text("a,b\n1,2\n"), "missing columns"),
    ("nan-pose", TRAJECTORY, _nan_pose, "NaN"),
    ("no-poses", TRAJECTORY, lambda p: p.write_text(",".join(layout.CLOSED_LOOP_COLUMNS) + "\n"),
     "no poses"),
    ("poses-elsewhere", TRAJECTORY, _shift_trajectory_clock, "no video frame has a pose"),
    ("unreadable-calibration", CALIBRATION, lambda p: p.write_text("{not json\n"),
     "not a calibration record"),
    ("calibration-without-rgb", CALIBRATION,
     lambda p: p.write_text('{"tracking_timestamp_us": 1, "CameraCalibrations": []}\n'),
     "no 'camera-rgb'"),
]  # fmt: skip


@pytest.mark.parametrize("rel, breaks, words", [b[1:] for b in BREAKAGES],
                         ids=[b[0] for b in BREAKAGES])  # fmt: skip
def test_a_broken_take_fails_alone(root, tmp_path, capsys, rel, breaks, words):
    breaks(root / rel)
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    assert rc == 1
    errors = _error_lines(err)
    assert len(errors) == 1, err
    assert TAKE1 in errors[0] and str(root / rel) in errors[0] and words in errors[0]
    assert _scenes(tmp_path / "out") == [TAKE2]  # no scene, no temporary folder
    assert "prepared 1 of 2" in out and f"failed: 1: {TAKE1}" in out


def test_missing_timesync_fails_both_takes_of_the_capture(root, tmp_path, capsys):
    path = root / "captures/fixt_k1" / layout.TIMESYNC_CSV
    path.unlink()
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    errors = _error_lines(err)
    assert rc == 1 and len(errors) == 2
    for take, line in zip((TAKE1, TAKE2), errors, strict=True):
        assert line.startswith(f"error: {take}: {path}: file not found")
    assert _scenes(tmp_path / "out") == [] and "prepared 0 of 2" in out


def test_timesync_without_rgb_times(root, tmp_path, capsys):
    path = root / "captures/fixt_k1" / layout.TIMESYNC_CSV
    lines = path.read_text().splitlines()
    k = lines[0].split(",").index("aria02_214-1_capture_timestamp_ns")
    rows = [line.split(",") for line in lines]
    for row in rows[1:]:
        row[k] = ""
    path.write_text("\n".join(",".join(row) for row in rows) + "\n")
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    errors = _error_lines(err)
    assert rc == 1 and len(errors) == 2 and all("no aria02 RGB times" in e for e in errors)
    assert _scenes(tmp_path / "out") == []


def test_annotation_naming_an_unknown_take(root, tmp_path, capsys):
    path = root / layout.KEYSTEP_FILES["train"]
    doc = json.loads(path.read_text())
    doc["annotations"]["ffffffff-0000-4000-8000-00000000dead"] = {
        "take_uid": "ffffffff-0000-4000-8000-00000000dead",
        "take_name": "ghost_take_3",
        "scenario": "Cooking Noodles",
        "segments": [],
    }
    path.write_text(json.dumps(doc))
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    errors = _error_lines(err)
    assert rc == 1 and len(errors) == 1
    assert (
        "ghost_take_3" in errors[0] and str(path) in errors[0] and "not in takes.json" in errors[0]
    )
    assert _scenes(tmp_path / "out") == [TAKE1, TAKE2]  # the real takes are fine
    assert "other problems: 1" in out


def test_unreadable_keystep_file(root, tmp_path, capsys):
    path = root / layout.KEYSTEP_FILES["val"]  # holds take 2
    path.write_text("{")
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    assert rc == 1 and any(str(path) in line for line in _error_lines(err))
    assert _scenes(tmp_path / "out") == [TAKE1]


def test_malformed_segment(root, tmp_path, capsys):
    path = root / layout.KEYSTEP_FILES["train"]
    doc = json.loads(path.read_text())
    del next(iter(doc["annotations"].values()))["segments"][1]["end_time"]
    path.write_text(json.dumps(doc))
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys)
    [line] = _error_lines(err)
    assert rc == 1 and TAKE1 in line and str(path) in line and "segment 1" in line
    assert _scenes(tmp_path / "out") == [TAKE2]


def test_missing_takes_json(root, tmp_path, capsys):
    (root / layout.TAKES_JSON).unlink()
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys)
    assert rc == 2 and str(root / layout.TAKES_JSON) in err and "file not found" in err


def test_unknown_take_name_on_the_command_line(root, tmp_path, capsys):
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys, "--takes", TAKE2, "nope_9")
    [line] = _error_lines(err)
    assert rc == 1 and "nope_9" in line and "no such take" in line
    assert _scenes(tmp_path / "out") == [TAKE2]


def test_bad_rephrasings_file(root, tmp_path, capsys):
    path = tmp_path / "r.json"
    path.write_text('{"Boil water": "not a list"}')
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys, "--rephrasings", str(path))
    assert rc == 2 and str(path) in err


def test_a_failure_while_writing_leaves_no_partial_scene(root, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert fx.run_prepare(root, out, capsys)[0] == 0
    before = (out / "scenes" / TAKE1 / "scene.json").read_text()
    frames_before = sorted((out / "scenes" / TAKE1 / "frames").iterdir())

    # Re-run, crashing after a few frames of take 1 have been written.
    real, calls = take_to_scene.clip_resize, []

    def flaky(image, size):
        calls.append(1)
        if len(calls) == 4:
            raise OSError("disk full")
        return real(image, size)

    monkeypatch.setattr(take_to_scene, "clip_resize", flaky)
    rc, out_text, err = fx.run_prepare(root, out, capsys, "--takes", TAKE1, "--image-size", "32")
    [line] = _error_lines(err)
    assert rc == 1 and TAKE1 in line and "disk full" in line
    # The earlier, complete scene is untouched; no temporary folder is left.
    assert _scenes(out) == [TAKE1, TAKE2]
    assert (out / "scenes" / TAKE1 / "scene.json").read_text() == before
    assert sorted((out / "scenes" / TAKE1 / "frames").iterdir()) == frames_before


def test_a_failed_first_run_leaves_nothing(root, tmp_path, capsys, monkeypatch):
    def crash(image, size):
        raise OSError("disk full")

    monkeypatch.setattr(take_to_scene, "clip_resize", crash)
    rc, _, _ = fx.run_prepare(root, tmp_path / "out", capsys)
    assert rc == 1 and _scenes(tmp_path / "out") == []
