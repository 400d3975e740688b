"""The data pipeline on inputs a demanding user would try: one clear line, nothing left behind.

Three groups: unparseable timesync cells (an error naming the file, row and
column; empty or NaN cells only lose the pose, with a warning naming
timesync.csv); a build that fails part-way leaves no folder or file under its
output; and broken takes.json, keystep, video and scene.json inputs each give
one line naming the file and the field, never a traceback. The CLI table at
the end runs the commands as subprocesses and compares the output folder
before and after.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import av
import egoexo_fixture as fx
import pytest
import scene_fixture

from data_pipeline import builder, egoexo
from data_pipeline import egoexo_layout as layout

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TAKE1, TAKE2 = "fixt_k1_1", "fixt_k1_2"
TIMESYNC = f"captures/fixt_k1/{layout.TIMESYNC_CSV}"
COLUMN = f"aria02_{layout.RGB_STREAM_ID}_capture_timestamp_ns"  # the RGB device time


@pytest.fixture
def root(egoexo_copy):
    return egoexo_copy


def _lines(err: str, kind: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith(f"{kind}:")]


def _snapshot(folder) -> dict[str, str]:
    """Every path under `folder` -> "dir" or the sha256 of its bytes ({} if it is absent)."""
    if not folder.exists():
        return {}
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        out[rel] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _take_rows(root, take: str) -> range:
    """The take's data rows of timesync.csv (0-based, as timesync_start_idx counts)."""
    records = json.loads((root / layout.TAKES_JSON).read_text())
    record = next(r for r in records if r["take_name"] == take)
    return range(record["timesync_start_idx"] + 1, record["timesync_end_idx"])


def _edit_timesync(root, take, rows_of, cell):
    """Sets the RGB time cell of `rows_of(take rows)` to `cell` (None: cut the row short)."""
    path = root / TIMESYNC
    lines = path.read_text().splitlines()
    k = lines[0].split(",").index(COLUMN)
    rows = list(rows_of(_take_rows(root, take)))
    for r in rows:
        cols = lines[r + 1].split(",")
        lines[r + 1] = ",".join(cols[:k] if cell is None else cols[:k] + [cell] + cols[k + 1 :])
    path.write_text("\n".join(lines) + "\n")
    return path, rows


def _every_other(rows):
    return rows[::2]


# ---------------------------------------------------------------------------
# timesync.csv
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("cell", ["garbage", "12abc", "inf", "-inf", "1e999", None])
def test_unparseable_timesync_cells_fail_their_take_naming_row_and_column(
    root, tmp_path, capsys, cell
):
    # Half of take 1's RGB times are not numbers; take 2's rows (same file) are fine.
    path, rows = _edit_timesync(root, TAKE1, _every_other, cell)
    rc, out, err = fx.run_prepare(root, tmp_path / "out", capsys)
    [line] = _lines(err, "error")
    assert rc == 1 and line.startswith(f"error: {TAKE1}: {path}: row {rows[0]} (line ")
    assert repr(COLUMN) in line and f"{len(rows) - 1} more" in line
    assert not _lines(err, "warning")
    assert sorted(p.name for p in (tmp_path / "out" / "scenes").iterdir()) == [TAKE2]
    assert f"failed: 1: {TAKE1}" in out


def test_a_bad_rerun_keeps_the_earlier_scenes(root, tmp_path, capsys):
    out = tmp_path / "out"
    assert fx.run_prepare(root, out, capsys)[0] == 0
    before = _snapshot(out)
    _edit_timesync(root, TAKE1, _every_other, "garbage")
    assert fx.run_prepare(root, out, capsys)[0] == 1
    # Take 1's earlier scene is untouched; take 2's is rewritten with the same bytes.
    assert _snapshot(out) == before


@pytest.mark.parametrize("cell", ["", "nan", "NaN"])
def test_empty_or_nan_timesync_cells_only_lose_the_pose_and_say_so(root, tmp_path, capsys, cell):
    path, rows = _edit_timesync(root, TAKE1, lambda rows: rows[10:20], cell)
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys)
    assert rc == 0 and not _lines(err, "error")
    # The frames lack a time, not a trajectory sample: the warning names timesync.csv.
    [line] = _lines(err, "warning")
    assert line.startswith(f"warning: {TAKE1}: {path}: 10 of ")
    assert repr(COLUMN) in line and f"first at row {rows[0]}" in line
    assert layout.TRAJECTORY_CSV not in line
    scene = json.loads((tmp_path / "out" / "scenes" / TAKE1 / "scene.json").read_text())
    assert scene["stats"]["frames_without_pose"] == 10
    assert not {f["index"] for f in scene["frames"]} & set(range(10, 20))


def test_frames_beyond_the_trajectory_warn_naming_the_trajectory(root, tmp_path, capsys):
    # Drop the trajectory's last second: the last frames have a time but no pose near it.
    path = root / "takes" / TAKE1 / layout.TRAJECTORY_CSV
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[: -int(fx.TRAJ_RATE_HZ * 1.3)]) + "\n")
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys)
    [line] = _lines(err, "warning")
    assert rc == 0 and line.startswith(f"warning: {TAKE1}: {path}: ") and "no pose" in line


# ---------------------------------------------------------------------------
# prepare: takes.json, keysteps and videos that are wrong in one field
# ---------------------------------------------------------------------------


def _edit_json(rel, fn):
    def edit(root):
        path = root / rel
        doc = json.loads(path.read_text())
        fn(doc)
        path.write_text(json.dumps(doc))

    return edit


def _take1(doc):
    return next(r for r in doc if r["take_name"] == TAKE1)


def _segment(k):
    def get(doc):
        return next(iter(doc["annotations"].values()))["segments"][k]

    return get


def _rewrite_video(root, frames=slice(None)):
    """Take 1's video re-encoded with its index first (faststart), keeping `frames` of it."""
    path = root / "takes" / TAKE1 / "frame_aligned_videos" / "aria02_214-1.mp4"
    with egoexo.RgbVideo(path) as video:
        fps, images = video.fps, [f.to_ndarray(format="rgb24") for _, f in video.frames()]
    with av.open(str(path), "w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.height, stream.width = images[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for image in images[frames]:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())
    return path


def _faststart_truncated(root, fraction=0.6):
    """Take 1's video rewritten with its index first, then cut: it decodes part-way.

    Where the cut falls decides whether FFmpeg reports an error or just ends
    (it differs between machines); either way the file is named as cut short.
    """
    path = _rewrite_video(root)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


@pytest.mark.parametrize("fraction", [0.45, 0.6, 0.75, 0.9, 0.99])
def test_a_video_cut_short_is_named_wherever_the_cut_falls(root, fraction):
    _faststart_truncated(root, fraction)
    path = root / VIDEO1
    with pytest.raises(egoexo.EgoExoError, match="corrupt video: decoding failed after") as e:
        with egoexo.RgbVideo(path) as video:
            for _ in video.frames():
                pass
    assert str(path) in str(e.value)


@pytest.mark.parametrize("images", ["still", "all"])
def test_a_video_shorter_than_its_timesync_uses_its_frames(root, tmp_path, capsys, images):
    """A whole video with fewer frames than timesync rows: a warning, and the frames it has."""
    _rewrite_video(root, slice(0, 100))
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys, "--images", images)
    assert rc == 0, err
    [line] = [w for w in _lines(err, "warning") if "timesync rows" in w]
    assert str(root / VIDEO1) in line and "100 video frames" in line and "first 100" in line
    scene = json.loads((tmp_path / "out" / "scenes" / TAKE1 / "scene.json").read_text())
    assert scene["frames"] and all(f["index"] < 100 for f in scene["frames"])


TAKES, TRAIN = layout.TAKES_JSON, layout.KEYSTEP_FILES["train"]
VIDEO1 = f"takes/{TAKE1}/frame_aligned_videos/aria02_214-1.mp4"

# (id, how take 1's inputs break, file named, words the one line must contain, exit status)
PROBES = [
    ("takes-not-json", lambda r: (r / TAKES).write_text('[{"take_name": '), TAKES,
     "unreadable JSON", 2),
    ("take-name-a-list", _edit_json(TAKES, lambda d: _take1(d).update(take_name=["x"])), TAKES,
     "'take_name' must be a non-empty string", 2),
    ("take-name-a-path", _edit_json(TAKES, lambda d: _take1(d).update(take_name="../x")), TAKES,
     "'take_name' must be a folder name", 1),
    ("capture-a-string", _edit_json(TAKES, lambda d: _take1(d).update(capture="c")), TAKES,
     "'capture' must be an object", 1),
    ("camera-a-string", _edit_json(TAKES, lambda d: _take1(d)["capture"].update(cameras=["a"])),
     TAKES, "'capture.cameras' must be a list of objects", 1),
    ("videos-a-string",
     _edit_json(TAKES, lambda d: _take1(d).update(frame_aligned_videos="v")), TAKES,
     "'frame_aligned_videos' must be an object", 1),
    ("start-idx-a-word",
     _edit_json(TAKES, lambda d: _take1(d).update(timesync_start_idx="soon")), TAKES,
     "'timesync_start_idx' must be an integer", 1),
    ("end-before-start", _edit_json(TRAIN, lambda d: _segment(1)(d).update(end_time=0.5)), TRAIN,
     "segment 1: end_time 0.5 is before start_time", 1),
    ("start-a-word", _edit_json(TRAIN, lambda d: _segment(1)(d).update(start_time="soon")),
     TRAIN, "segment 1: field 'start_time' is not a number", 1),
    ("segments-a-number",
     _edit_json(TRAIN, lambda d: next(iter(d["annotations"].values())).update(segments=3)),
     TRAIN, "field 'segments' must be a list", 1),
    ("segment-a-string",
     _edit_json(TRAIN, lambda d: next(iter(d["annotations"].values()))["segments"].append("s")),
     TRAIN, "must be an object", 1),
    ("video-truncated-after-its-index", _faststart_truncated, VIDEO1,
     "corrupt video: decoding failed after", 1),
]  # fmt: skip


@pytest.mark.parametrize("breaks, rel, words, status", [p[1:] for p in PROBES],
                         ids=[p[0] for p in PROBES])  # fmt: skip
def test_a_broken_input_is_one_line_naming_file_and_field(
    root, tmp_path, capsys, breaks, rel, words, status
):
    breaks(root)
    rc, _, err = fx.run_prepare(root, tmp_path / "out", capsys)  # a traceback would raise here
    [line] = _lines(err, "error")
    assert rc == status and str(root / rel) in line and words in line, line
    assert len(err.splitlines()) <= 3, err
    scenes = tmp_path / "out" / "scenes"
    assert not scenes.exists() or TAKE1 not in [p.name for p in scenes.iterdir()]


def test_a_failed_only_take_leaves_no_output_folder(root, tmp_path, capsys):
    _faststart_truncated(root)  # fails while writing frames, after prepare made its folders
    out = tmp_path / "deep" / "out"
    rc, _, err = fx.run_prepare(root, out, capsys, "--takes", TAKE1)
    assert rc == 1 and len(_lines(err, "error")) == 1
    assert not (tmp_path / "deep").exists()  # not even the folders prepare made for it


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------


@pytest.fixture
def scenes(tmp_path):
    scene_fixture.write_scenes(tmp_path / "data")
    return tmp_path / "data"


def _garbage_frame(data):
    take = scene_fixture.DEFAULT_TAKES[1][0]
    frame = sorted((data / "scenes" / take / "frames").iterdir())[3]
    frame.write_bytes(b"not a jpeg " * 40)
    return frame


def _build(data, out, capsys, *extra):
    rc = builder.main(["--data", str(data), "--out", str(out), *extra])
    return rc, capsys.readouterr().err


def test_a_failed_build_leaves_no_new_folder(scenes, tmp_path, capsys):
    frame = _garbage_frame(scenes)
    rc, err = _build(scenes, tmp_path / "new" / "tfds", capsys)
    assert rc == 1 and not (tmp_path / "new").exists()
    [line] = _lines(err, "error")
    assert line == f"error: {frame}: not a JPEG (no image format recognised)"
    # Beside another config's dataset: that one stays, byte for byte, and nothing is added.
    out = tmp_path / "tfds"
    good = tmp_path / "good"
    scene_fixture.write_scenes(good)
    assert _build(good, out, capsys, "--seed", "1")[0] == 0
    before = _snapshot(out)
    assert _build(scenes, out, capsys)[0] == 1
    assert _snapshot(out) == before
    # A failed --overwrite of that dataset leaves it as it was.
    assert _build(scenes, out, capsys, "--seed", "1", "--overwrite")[0] == 1
    assert _snapshot(out) == before


def test_build_into_a_file_is_one_line(scenes, tmp_path, capsys):
    out = tmp_path / "tfds"
    out.write_text("not a folder")
    rc, err = _build(scenes, out, capsys)
    assert rc == 1 and err.splitlines() == [f"error: {out}: not a folder (the TFDS output folder)"]
    assert out.read_text() == "not a folder"


# ---------------------------------------------------------------------------
# The commands as a user runs them
# ---------------------------------------------------------------------------


def _cli(*args):
    cmd = [sys.executable, "-m", "data_pipeline", *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def test_cli_prepare_with_garbage_timesync(root, tmp_path):
    path, rows = _edit_timesync(root, TAKE1, _every_other, "garbage")
    out = tmp_path / "out"
    res = _cli("prepare", "--root", root, "--out", out, "--min-still-frames", "5")
    assert res.returncode == 1
    assert len(res.stderr.splitlines()) <= 3, res.stderr
    [line] = _lines(res.stderr, "error")
    assert f"{path}: row {rows[0]}" in line and repr(COLUMN) in line
    # By design prepare still prepares the good take (take 2, same capture), so the
    # output folder does change: by take 2's scene, and by nothing of take 1.
    after = _snapshot(out)
    assert after and all(p.startswith(f"scenes/{TAKE2}") for p in after if p != "scenes")
    assert not any(TAKE1 in p for p in after)


def test_cli_build_with_a_garbage_jpeg(scenes, tmp_path):
    out = tmp_path / "tfds"
    frame = _garbage_frame(scenes)
    res = _cli("build", "--data", scenes, "--out", out)
    assert res.returncode == 1 and not out.exists()  # no empty dataset folders
    assert len(res.stderr.splitlines()) <= 3, res.stderr
    assert str(frame) in _lines(res.stderr, "error")[0]
