"""The Ego-Exo4D reader and `prepare` on generated data in the real layout.

The dataset (tests/egoexo_fixture.py) has two takes of one capture, a device
clock starting at ~8000 s with jitter and a gap, a known non-identity
T_device_rgb, pitched and rolled head poses, walking between stations, a task
done twice, overlapping segments and a segment past the video's end. Each
wrong reader in `WRONG_READERS` must fail the same checks the real one passes.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import egoexo_fixture as fx
import numpy as np
import pytest
from PIL import Image

from data_pipeline import __main__ as dp_main
from data_pipeline import egoexo, prepare, take_to_scene
from data_pipeline import egoexo_layout as layout
from data_pipeline import egoexo_writer as writer
from data_pipeline.scene import POSE_DEVICE, POSE_RGB
from slapjax import geometry

STRIDE, MIN_STILL = 2, 5


def _prepare(root, out, *extra) -> int:
    return prepare.main([
        "--root", str(root), "--out", str(out), "--frame-stride", str(STRIDE),
        "--min-still-frames", str(MIN_STILL), *extra,
    ])  # fmt: skip


def _scene(out, take_name) -> dict:
    return json.loads((out / "scenes" / take_name / "scene.json").read_text())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, egoexo_root):
    root, truths = egoexo_root, fx.truths()
    out = tmp_path_factory.mktemp("prepared")
    assert _prepare(root, out, "--rephrasings", str(root / layout.REPHRASINGS_JSON)) == 0
    return root, truths, out


def test_scenes_match_the_generated_truth(dataset):
    _, truths, out = dataset
    for truth in truths:
        fx.check_scene(_scene(out, truth.spec.take_name), fx.expected(truth, STRIDE, MIN_STILL))


def test_scene_fields_and_counts(dataset):
    _, truths, out = dataset
    take1, take2 = (_scene(out, t.spec.take_name) for t in truths)
    assert take1["kitchen"] == take2["kitchen"] == "fixtureuni/7"
    assert take1["take_uid"] == truths[0].spec.take_uid
    assert take1["scenario"] == "Cooking Noodles"
    assert (take1["fps"], take2["fps"]) == (10.0, 8.0)
    assert take1["pose_source"] == take2["pose_source"] == POSE_RGB
    assert take1["aria_id"] == "aria02"
    # Still frames: the standing phases (30+25+25+28 and 20+28+12 frames).
    assert (take1["stats"]["still_frames"], take2["stats"]["still_frames"]) == (108, 60)
    assert (take1["stats"]["kept_frames"], take2["stats"]["kept_frames"]) == (53, 30)
    assert len(take1["frames"]) == 53
    tasks = {t["id"]: t for t in take1["tasks"]}
    assert list(tasks) == ["101", "102", "105", "103"]  # by first start
    assert len(tasks["101"]["segments"]) == 2  # done twice, pooled
    assert tasks["103"]["segments"] == [[12.35, 15.0]]  # clipped to the video
    reasons = {d["id"]: d["reason"] for d in take1["dropped_tasks"]}
    assert set(reasons) == {"106", "107"} and "outside the video" in reasons["107"]
    # 102 and 105 overlap on frames 62..67: they belong to 102, which starts first.
    by_index = {f["index"]: f for f in take1["frames"]}
    assert by_index[64]["task"] == "102" and by_index[68]["task"] == "105"
    assert 64 in tasks["102"]["frames"] and 64 in tasks["105"]["frames"]
    for t in take1["tasks"]:
        assert t["frames"] == [
            f["index"] for f in take1["frames"]
            if any(a <= f["time_s"] <= b for a, b in t["segments"])
        ]  # fmt: skip
    for f in take1["frames"][:3]:
        with Image.open(out / "scenes" / take1["take_name"] / f["file"]) as im:
            assert im.size == (224, 224) and im.format == "JPEG"


def test_yaw_of_given_frames(dataset):
    """Frame 0 of each take: yaw = facing + 0.3 sin(0.5), whatever the pitch and roll."""
    _, truths, out = dataset
    for truth, facing in zip(truths, (0.2, -2.5), strict=True):
        f0 = _scene(out, truth.spec.take_name)["frames"][0]
        assert f0["index"] == 0
        assert f0["yaw"] == pytest.approx(facing + 0.3 * np.sin(0.5), abs=2e-3)
    # Frame 90 of take 1 is at the second stove spot, head turned to about -0.1 rad.
    f90 = next(f for f in _scene(out, "fixt_k1_1")["frames"] if f["index"] == 90)
    t = truths[0].frame_time_s[90] - truths[0].bounds[4]
    assert f90["yaw"] == pytest.approx(-0.1 + 0.3 * np.sin(2 * np.pi * 0.25 * t + 0.5), abs=2e-3)


def test_rephrasings_keep_annotator_texts_and_the_file(dataset):
    _, _, out = dataset
    boil = {t["id"]: t for t in _scene(out, "fixt_k1_1")["tasks"]}["101"]
    assert boil["description"] == "Boil water"
    assert boil["rephrasings"] == [
        "fill the pot and put it on the stove",
        "check the water is boiling",
        "bring water to a boil",
        "Boil some water",
    ]
    # Take 2's annotator already wrote "boil some water": no duplicate.
    boil2 = {t["id"]: t for t in _scene(out, "fixt_k1_2")["tasks"]}["101"]
    assert boil2["rephrasings"] == ["boil some water", "bring water to a boil"]
    # Identical to its description: not a rephrasing.
    assert {t["id"]: t for t in _scene(out, "fixt_k1_1")["tasks"]}["103"]["rephrasings"] == []


def test_both_calibration_formats_give_the_upright_rgb_camera(dataset):
    root, truths, _ = dataset
    for truth in truths:  # take 1: current format, take 2: stringified
        path = root / "takes" / truth.spec.take_name / layout.ONLINE_CALIBRATION
        calib = egoexo.read_rgb_calibration(path)
        np.testing.assert_allclose(calib.T_device_rgb, fx.T_DEVICE_RGB, atol=1e-9)
    text = (root / "takes/fixt_k1_2" / layout.ONLINE_CALIBRATION).read_text()
    assert isinstance(json.loads(text.splitlines()[0])["CameraCalibrations"], str)


def test_timesync_rows_and_column(dataset):
    root, truths, _ = dataset
    takes = {r["take_name"]: egoexo.parse_take(root, r) for r in egoexo.read_takes_json(root)}
    for truth in truths:
        take = takes[truth.spec.take_name]
        assert take.aria_id == "aria02" and take.timesync_start_idx > 0
        t = egoexo.read_frame_device_times(
            take.capture_dir / layout.TIMESYNC_CSV, take.aria_id,
            take.timesync_start_idx, take.timesync_end_idx,
        )  # fmt: skip
        np.testing.assert_array_equal(t.astype(np.int64), truth.spec.frame_device_time_ns)


def _matches_truth(out, truths) -> bool:
    try:
        for truth in truths:
            fx.check_scene(_scene(out, truth.spec.take_name), fx.expected(truth, STRIDE, MIN_STILL))
    except (AssertionError, FileNotFoundError):
        return False
    return True


def _ignore_timesync(monkeypatch, root, truths):
    """Device time = first frame's time + index / fps (a nominal clock)."""
    fps_of = {t.spec.take_name: t.spec.fps for t in truths}
    fps = {r["timesync_start_idx"]: fps_of[r["take_name"]] for r in egoexo.read_takes_json(root)}
    real = egoexo.read_frame_device_times

    def nominal(path, aria_id, start, end):
        t = real(path, aria_id, start, end)
        return t[0] + np.arange(len(t)) * 1e9 / fps[start]

    monkeypatch.setattr(egoexo, "read_frame_device_times", nominal)


def _timesync_off_by_one(monkeypatch, root, truths):
    """Frame i = row start_idx + i (forgetting the + 1)."""
    real = egoexo.read_frame_device_times
    monkeypatch.setattr(
        egoexo, "read_frame_device_times", lambda p, a, s, e: real(p, a, s - 1, e - 1)
    )


def _reader_ignores_calibration(monkeypatch, root, truths):
    monkeypatch.setattr(egoexo, "read_rgb_calibration", lambda path: None)


def _writer_ignores_calibration(monkeypatch, root, truths):
    """The calibration a writer would emit if it dropped T_device_rgb (camera = device)."""
    for truth in truths:
        spec = dataclasses.replace(truth.spec, T_device_rgb=layout.upright_rgb_in_device())
        path = root / "takes" / spec.take_name / layout.ONLINE_CALIBRATION
        writer._write_online_calibration(path, spec)


def _assume_30_fps(monkeypatch, root, truths):
    monkeypatch.setattr(egoexo.RgbVideo, "fps", property(lambda self: 30.0))


WRONG_READERS = [
    _ignore_timesync,
    _timesync_off_by_one,
    _reader_ignores_calibration,
    _writer_ignores_calibration,
    _assume_30_fps,
]


@pytest.mark.parametrize("wrong", WRONG_READERS, ids=lambda f: f.__name__.strip("_"))
def test_a_wrong_reader_fails_the_checks(dataset, tmp_path, monkeypatch, wrong):
    root, truths, _ = dataset
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    wrong(monkeypatch, copy, truths)
    _prepare(copy, tmp_path / "out")
    assert not _matches_truth(tmp_path / "out", truths)


def test_without_calibration_the_device_pose_is_used(dataset, tmp_path):
    root, truths, _ = dataset
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    (copy / "takes/fixt_k1_1" / layout.ONLINE_CALIBRATION).unlink()
    assert _prepare(copy, tmp_path / "out", "--takes", "fixt_k1_1") == 0
    scene = _scene(tmp_path / "out", "fixt_k1_1")
    assert scene["pose_source"] == POSE_DEVICE and scene["source"]["calibration"] is None
    truth = truths[0]
    for f in scene["frames"][::5]:
        T = truth.device_pose(truth.frame_time_s[f["index"]])
        np.testing.assert_allclose(f["position"], T[:3, 3], atol=0.01)
        yaw = geometry.camera_yaw(T[:3, :3], egoexo.DEVICE_IMAGE_UP)
        assert abs(geometry.wrap_angle(f["yaw"] - yaw)) < 3e-3


def test_takes_and_scenario_filter_select(dataset, tmp_path, capsys):
    root, _, _ = dataset
    assert _prepare(root, tmp_path / "a", "--takes", "fixt_k1_2") == 0
    assert [p.name for p in (tmp_path / "a" / "scenes").iterdir()] == ["fixt_k1_2"]
    assert _prepare(root, tmp_path / "b", "--scenario-filter", "baking") == 1  # nothing prepared
    assert "2 (scenario filter)" in capsys.readouterr().out
    assert _prepare(root, tmp_path / "c", "--scenario-filter", "COOKING") == 0


def test_sample_fps_sets_the_stride(dataset, tmp_path):
    root, _, _ = dataset
    args = ["--root", str(root), "--out", str(tmp_path), "--sample-fps", "2.5"]
    assert prepare.main(args + ["--image-size", "16", "--min-still-frames", "5"]) == 0
    scene = _scene(tmp_path, "fixt_k1_1")
    assert scene["stats"]["frame_stride"] == 4 and scene["image_size"] == 16
    assert all(f["index"] % 4 == 0 for f in scene["frames"])


def test_rerun_replaces_a_scene(dataset, tmp_path):
    root, _, _ = dataset
    assert _prepare(root, tmp_path, "--takes", "fixt_k1_1") == 0
    assert _prepare(root, tmp_path, "--takes", "fixt_k1_1", "--image-size", "32") == 0
    assert _scene(tmp_path, "fixt_k1_1")["image_size"] == 32
    assert sorted(p.name for p in (tmp_path / "scenes").iterdir()) == ["fixt_k1_1"]


def test_the_448_copy_is_decoded_when_present(dataset, tmp_path):
    root, _, _ = dataset
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    videos = copy / "takes/fixt_k1_1/frame_aligned_videos"
    (videos / "downscaled/448").mkdir(parents=True)
    shutil.copy(videos / "aria02_214-1.mp4", videos / "downscaled/448")
    args = ("--takes", "fixt_k1_1")
    assert _prepare(copy, tmp_path / "auto", *args) == 0
    assert _prepare(copy, tmp_path / "full", *args, "--video", "full") == 0
    auto, full = (_scene(tmp_path / d, "fixt_k1_1")["source"]["video"] for d in ("auto", "full"))
    assert auto.endswith("downscaled/448/aria02_214-1.mp4")
    assert full == "takes/fixt_k1_1/frame_aligned_videos/aria02_214-1.mp4"


def test_clip_resize_crops_the_centre():
    image = Image.new("RGB", (64, 32), (0, 0, 0))
    image.paste((255, 255, 255), (16, 0, 48, 32))  # the centre square is white
    out = take_to_scene.clip_resize(image, 16)
    assert out.size == (16, 16) and min(out.getdata())[0] > 200


def test_cli_dispatcher_reaches_prepare(capsys):
    with pytest.raises(SystemExit) as e:
        dp_main.main(["prepare", "--help"])
    assert e.value.code == 0 and "--velocity-threshold" in capsys.readouterr().out
