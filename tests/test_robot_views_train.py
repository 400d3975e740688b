"""Training views like a robot's: `python -m data_pipeline robot-views` on a tiny kitchen.

A rendered training view must be paired with its take's tasks like a moving frame: its
target the task's region moved into that camera's egocentric frame (computed here from
the camera matrix by hand), its image the renderer's view of that pose; it must never be
held out, and the held-out frames and every video frame's example must be what a build
without rendered views gives; 0 views changes no byte; the poses keep the free-floor and
pitch rules and come from a stream apart from the evaluation's.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil

import numpy as np
import pytest
import tensorflow_datasets as tfds
from PIL import Image

from data_pipeline import builder, prepare, rendered_views
from data_pipeline.scene import SCENE_FILE, SceneError, load_scenes
from data_pipeline.synth import dataset
from experiments import synthetic
from slapjax.sim import ground_truth, render, robot_views, world

TINY = dict(
    kitchens=1,
    takes_per_kitchen=2,
    seed=13,
    image_size=32,
    fps=10.0,
    keystep_range=(3, 4),
    progress=False,
)
PER_TAKE = 5


def _examples(path) -> dict[str, dict]:
    """{"take/frame": example} of a built dataset."""
    source = tfds.builder_from_directory(str(path)).as_data_source()["train"]
    return {f"{e['take_name'].decode()}/{int(e['frame_index'])}": e for e in source}


def _tree_digest(folder: pathlib.Path) -> str:
    h = hashlib.sha1()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(raw, prepared without views, prepared with PER_TAKE views, their two datasets)."""
    root = tmp_path_factory.mktemp("rvtrain")
    raw = root / "egoexo"
    dataset.generate(raw, **TINY)
    flags = ["--rephrasings", str(raw / "rephrasings.json"), "--image-size", "32"]
    plain = root / "plain"
    assert prepare.main(["--root", str(raw), "--out", str(plain), "--images", "all", *flags]) == 0
    views = root / "views"
    shutil.copytree(plain, views)
    argv = ["--data", str(views), "--ground-truth", str(raw), "--per-take", str(PER_TAKE)]
    assert rendered_views.main(argv) == 0
    built = builder.build(plain, root / "tfds_plain"), builder.build(views, root / "tfds_views")
    return raw, plain, views, built


def test_rendered_targets_are_the_regions_in_each_cameras_frame(data):
    raw, _, views, (_, path) = data
    truth = ground_truth.load(str(raw))
    table = json.loads((path / "tasks.json").read_text())
    examples = _examples(path)
    scenes = load_scenes(views)
    checked = 0
    for scene in scenes:
        take = scene["take_name"]
        rendered = [f for f in scene["frames"] if rendered_views.is_rendered(f)]
        assert len(rendered) == PER_TAKE
        # The poses again, from the take's own stream: the scene's frames are these cameras.
        T = robot_views.sample_poses(
            truth.kitchens[scene["kitchen"]],
            PER_TAKE,
            rendered_views.train_rng(0, take),
            height=rendered_views.take_height(truth, scene["kitchen"], take),
            min_distance=0.0,
        )
        images, _ = render.render_frames(truth.kitchens[scene["kitchen"]], T, 32, cull=False)
        tasks = [t for t in table["tasks"] if t["take_name"] == take]
        for k, frame in enumerate(rendered):
            e = examples[f"{take}/{frame['index']}"]
            assert not e["heldout"] and not e["still"] and e["active_target"] == -1
            # The image is the renderer's view of that pose, through a JPEG.
            with Image.open(scene["_dir"] / frame["file"]) as im:
                assert np.abs(np.asarray(im, int) - images[k]).mean() < 8
            # The ego frame by hand: the camera centre; x the forward axis levelled, z up.
            forward = T[k, :3, 2]
            x = np.array([forward[0], forward[1], 0.0]) / np.hypot(forward[0], forward[1])
            y = np.cross([0.0, 0.0, 1.0], x)
            for slot, task in enumerate(tasks):
                assert e["task_index"][slot] == task["index"]
                assert bool(e["task_seen"][slot]) == task["seen"]
                d = np.asarray(task["mean"]) - T[k, :3, 3]
                want = np.array([d @ x, d @ y, d[2]])
                # float32 storage of metre-sized coordinates: a few float32 ulps.
                np.testing.assert_allclose(e["target_mean"][slot], want, atol=4e-6)
                assert e["target_sigma"][slot] == np.float32(task["sigma"])
            checked += 1
    assert checked == PER_TAKE * len(scenes)


def test_never_held_out_and_video_frames_unchanged(data):
    _, _, _, (plain, views) = data
    a, b = _examples(plain), _examples(views)
    assert set(a) < set(b) and len(b) - len(a) == PER_TAKE * TINY["takes_per_kitchen"]
    for key, e in b.items():
        if key not in a:
            assert int(key.split("/")[1]) >= rendered_views.RENDERED_INDEX
            assert not e["heldout"]
            continue
        for field, value in a[key].items():
            np.testing.assert_array_equal(e[field], value, err_msg=f"{key} {field}")
    ta = json.loads((plain / "tasks.json").read_text())
    tb = json.loads((views / "tasks.json").read_text())
    assert [t["heldout_frames"] for t in ta["takes"]] == [t["heldout_frames"] for t in tb["takes"]]
    assert ta["tasks"] == tb["tasks"]


def test_zero_views_writes_nothing_and_a_rerun_writes_the_same(data, tmp_path):
    raw, plain, views, _ = data
    before = _tree_digest(plain)
    assert rendered_views.add_robot_views(plain, str(raw), per_take=0) == 0
    assert _tree_digest(plain) == before
    # The recipe's default is today's data and budget.
    c = synthetic.get_config(None)
    assert c.data.dir == "data/synthetic_all/tfds" and c.train.epochs == synthetic.EPOCHS["all"]
    assert synthetic.data_root("data/synthetic", "all", 0) == "data/synthetic_all"
    c = synthetic.get_config("robot_views=100")
    assert c.data.dir == "data/synthetic_all_rv100/tfds"
    assert c.train.epochs < synthetic.EPOCHS["all"]
    # Rendering again replaces the views with the same ones.
    again = tmp_path / "again"
    shutil.copytree(views, again)
    rendered_views.add_robot_views(again, str(raw), per_take=PER_TAKE)
    assert _tree_digest(again) == _tree_digest(views)


def test_poses_keep_the_rules_apart_from_the_evaluations(data):
    raw, _, views, _ = data
    truth = ground_truth.load(str(raw))
    for scene in load_scenes(views):
        kitchen = truth.kitchens[scene["kitchen"]]
        frames = [f for f in scene["frames"] if rendered_views.is_rendered(f)]
        xy = np.array([f["position"][:2] for f in frames])
        j, i = (xy // world.GRID_RESOLUTION).astype(int).T[::-1]
        assert kitchen.walkable()[j, i].all()
        height = rendered_views.take_height(truth, scene["kitchen"], scene["take_name"])
        assert all(f["position"][2] == pytest.approx(height) for f in frames)
        evaluation = robot_views.sample_poses(
            kitchen, PER_TAKE, robot_views.view_rng(0, kitchen.key), height=height
        )
        assert np.linalg.norm(evaluation[:, None, :2, 3] - xy[None], axis=-1).min() > 1e-6
        assert scene["robot_views"]["per_take"] == PER_TAKE


def _below_video(scene: dict) -> None:
    """Moves the first rendered frame to a free index below the video frames' largest."""
    used = {f["index"] for f in scene["frames"]}
    video = max(f["index"] for f in scene["frames"] if not f.get("rendered"))
    frame = next(f for f in scene["frames"] if f.get("rendered"))
    frame["index"] = max(i for i in range(video) if i not in used)


def _first_rendered(**fields):
    def change(scene: dict) -> None:
        next(f for f in scene["frames"] if f.get("rendered")).update(fields)

    return change


@pytest.mark.parametrize(
    "change, message",
    [
        (_below_video, "is not above every video frame"),
        (_first_rendered(still=True), "rendered must be true, with still false"),
        (_first_rendered(rendered="yes"), "rendered must be true"),
    ],
)
def test_scene_check_refuses_misplaced_rendered_frames(data, tmp_path, change, message):
    _, _, views, _ = data
    copy = tmp_path / "copy"
    shutil.copytree(views, copy)
    path = sorted((copy / "scenes").iterdir())[0] / SCENE_FILE
    scene = json.loads(path.read_text())
    change(scene)
    path.write_text(json.dumps(scene))
    with pytest.raises(SceneError, match=message):
        load_scenes(copy)


def test_bad_count_and_unknown_kitchen_are_one_line_errors(data, tmp_path, capsys):
    raw, plain, _, _ = data
    with pytest.raises(ValueError, match="--per-take must be a non-negative integer"):
        rendered_views.add_robot_views(plain, str(raw), per_take=-1)
    copy = tmp_path / "other"
    shutil.copytree(plain, copy)
    path = next((copy / "scenes").iterdir()) / SCENE_FILE
    scene = json.loads(path.read_text())
    scene.update(kitchen="synth/9999", physical_setting_uid="9999")
    path.write_text(json.dumps(scene))
    argv = ["--data", str(copy), "--ground-truth", str(raw), "--per-take", "1"]
    assert rendered_views.main(argv) == 1
    assert "kitchen 'synth/9999' is not in the ground truth" in capsys.readouterr().err
    # Leaving that kitchen out renders the others.
    assert rendered_views.main([*argv, "--exclude-kitchens", "synth/9999"]) == 0
