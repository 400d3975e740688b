"""The TFDS builder: round trip of rectified targets, seeded splits, bad scenes."""

import json

import numpy as np
import pytest
import scene_fixture
import tensorflow_datasets as tfds

from data_pipeline import builder, splits
from data_pipeline.scene import load_scenes
from slapjax import dataset_schema, regions
from slapjax.dataset_schema import TASK_TABLE


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("build")
    scenes = scene_fixture.write_scenes(root / "data")
    path = builder.build(root / "data", root / "tfds", seed=3)
    return scenes, path


def read_all(path):
    source = tfds.builder_from_directory(str(path)).as_data_source(split="train")
    return [source[i] for i in range(len(source))]


def test_round_trip_targets_are_regions_in_each_image_frame(built):
    scenes, path = built
    table = json.loads((path / TASK_TABLE).read_text())
    examples = read_all(path)
    assert len(examples) == sum(len(s["frames"]) for s in scenes.values())
    T = max(len(s["tasks"]) for s in scenes.values())
    assert table["num_targets"] == T
    seen_keys = set()
    for ex in examples:
        take = ex["take_name"].decode()
        scene = scenes[take]
        frame = next(f for f in scene["frames"] if f["index"] == ex["frame_index"])
        seen_keys.add((take, frame["index"]))
        tasks = scene["tasks"]
        K = len(tasks)
        mean, sigma = regions.region_to_ego(
            np.array([t["mean"] for t in tasks]),
            np.array([t["sigma"] for t in tasks]),
            np.array(frame["position"]),
            frame["yaw"],
        )
        assert ex["target_mean"].shape == (T, 3) and ex["target_mean"].dtype == np.float32
        np.testing.assert_allclose(ex["target_mean"][:K], mean, atol=1e-5)
        np.testing.assert_allclose(ex["target_sigma"][:K], sigma, rtol=1e-6)
        np.testing.assert_array_equal(ex["task_mask"], np.arange(T) < K)
        np.testing.assert_allclose(ex["position"], frame["position"], atol=1e-6)
        assert ex["yaw"] == pytest.approx(frame["yaw"], abs=1e-6)
        # Targets name their tasks through the table, in the scene's order.
        rows = [table["tasks"][i] for i in ex["task_index"][:K]]
        assert [r["task_id"] for r in rows] == [t["id"] for t in tasks]
        assert all(r["take_name"] == take for r in rows)
        np.testing.assert_array_equal(ex["task_seen"][:K], [r["seen"] for r in rows])
        assert not ex["task_seen"][K:].any() and (ex["task_index"][K:] == -1).all()
        active = [t["id"] for t in tasks].index(frame["task"]) if frame["task"] else -1
        assert ex["active_target"] == active
        assert table["kitchens"][ex["kitchen_index"]] == ex["kitchen"].decode() == scene["kitchen"]
        assert table["takes"][ex["take_index"]]["take_name"] == take
        # The image is this frame's (each fixture frame has its own flat colour).
        colour = ex["image"].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(colour, scene_fixture.frame_colour(take, frame["index"]), atol=3)
    assert len(seen_keys) == len(examples)


def test_splits_and_side_table(built):
    scenes, path = built
    table = json.loads((path / TASK_TABLE).read_text())
    examples = read_all(path)
    for take in table["takes"]:
        scene = scenes[take["take_name"]]
        n = len(scene["frames"])
        # Held-out images: one consecutive block in frame order, 10% of the take.
        frames = sorted(
            (ex["frame_index"], ex["heldout"])
            for ex in examples
            if ex["take_name"].decode() == take["take_name"]
        )
        flags = np.array([h for _, h in frames])
        block = np.flatnonzero(flags)
        assert len(block) == max(1, round(0.1 * n))
        assert np.all(np.diff(block) == 1)
        assert take["heldout_frames"] == [frames[block[0]][0], frames[block[-1]][0]]
        # Seen tasks: 80% of the take's tasks.
        rows = [table["tasks"][i] for i in take["tasks"]]
        assert sum(r["seen"] for r in rows) == round(0.8 * len(scene["tasks"]))
        for r, t in zip(rows, scene["tasks"], strict=True):
            assert r["description"] == t["description"] and r["rephrasings"] == t["rephrasings"]
            assert r["mean"] == t["mean"] and r["sigma"] == t["sigma"]
    info = tfds.builder_from_directory(str(path)).info
    assert info.metadata["seed"] == 3
    assert info.metadata["seen_fraction"] == 0.8 and info.metadata["heldout_fraction"] == 0.1
    assert path.parts[-3:] == ("slap_scenes", "seed3", "1.0.0")


def test_the_dataset_has_the_schemas_features_and_files(built):
    _, path = built
    info = tfds.builder_from_directory(str(path)).info
    sizes = {"S": info.metadata["image_size"], "T": info.metadata["num_targets"]}
    sizes["K"] = info.metadata["num_modes"]
    # The fixture's scenes have no headings (tests/test_headings_data.py builds some that do).
    features = {
        k: f for k, f in dataset_schema.FEATURES.items() if k not in dataset_schema.HEADING_FEATURES
    }
    assert sorted(info.features) == sorted(features)
    for name, feature in features.items():
        built_feature = info.features[name]
        want = np.dtype(object) if feature.dtype is str else np.dtype(feature.dtype)
        assert np.dtype(built_feature.np_dtype) == want, name
        assert tuple(built_feature.shape) == feature.resolved_shape(sizes), name
    assert sorted(info.metadata) == sorted(dataset_schema.METADATA_KEYS)
    for name in (dataset_schema.DATASET_INFO, dataset_schema.FEATURES_FILE, TASK_TABLE):
        assert (path / name).is_file(), name
    assert (path / dataset_schema.METADATA).is_file()
    assert dataset_schema.dataset_dir(path.parents[2]) == path


def test_splits_deterministic_and_independent_between_takes(tmp_path):
    data = _write(tmp_path)
    # prepare's temporaries (dot-folders) are not scenes.
    (data / "scenes" / ".half.123.tmp").mkdir()
    (data / "scenes" / ".half.123.tmp" / "scene.json").write_text("{")
    scenes = load_scenes(data)
    assert len(scenes) == len(scene_fixture.DEFAULT_TAKES)

    def plan(s, seed):
        p = splits.make_plan(s, seed=seed, seen_fraction=0.8, heldout_fraction=0.1)
        return {
            sc["take_name"]: (list(seen), block)
            for sc, seen, block in zip(p.scenes, p.seen, p.blocks, strict=True)
        }

    a = plan(scenes, 0)
    assert plan(scenes, 0) == a
    assert plan(scenes[1:], 0) == {k: v for k, v in a.items() if k != scenes[0]["take_name"]}
    assert any(plan(scenes, seed) != a for seed in (1, 2, 3))


def _write(root, **kw):
    scene_fixture.write_scenes(root / "data", **kw)
    return root / "data"


def _edit_scene(data, take, fn):
    path = data / "scenes" / take / "scene.json"
    scene = json.loads(path.read_text())
    fn(scene)
    path.write_text(json.dumps(scene))


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: s.pop("frames"), "missing field 'frames'"),
        (
            lambda s: s["frames"][2].update(yaw=float("nan")),
            "frames[2].yaw must be a finite number",
        ),
        (lambda s: s["tasks"][1].update(sigma=0.0), "tasks[1].sigma must be a positive"),
        (lambda s: s["tasks"][1].update(mean=[1, 2]), "tasks[1].mean must be 3 finite numbers"),
        (lambda s: s["tasks"][1].update(id=s["tasks"][0]["id"]), "appears twice"),
        (lambda s: s.update(image_size=64), "different image_size"),
        # A frame file must be the scene's own: not absolute, not through "..".
        (lambda s: s["frames"][0].update(file="/etc/hostname"), "frames[0].file must be a path"),
        (
            lambda s: s["frames"][0].update(file=f"../{s['take_name']}/{s['frames'][0]['file']}"),
            "frames[0].file must be a path inside the scene folder",
        ),
    ],
)
def test_bad_scene_is_reported_and_nothing_written(tmp_path, capsys, edit, message):
    data = _write(tmp_path)
    take = scene_fixture.DEFAULT_TAKES[1][0]
    _edit_scene(data, take, edit)
    out = tmp_path / "tfds"
    assert builder.main(["build", "--data", str(data), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert message in err
    assert take in err
    assert not out.exists() or not list(out.rglob("*.array_record*"))


def test_missing_and_wrong_size_images(tmp_path, capsys):
    data = _write(tmp_path)
    take = scene_fixture.DEFAULT_TAKES[0][0]
    frames = sorted((data / "scenes" / take / "frames").iterdir())
    frames[0].unlink()
    assert builder.main(["--data", str(data), "--out", str(tmp_path / "a")]) == 1
    assert "frame file(s) missing" in capsys.readouterr().err
    # A JPEG of the wrong size is only seen while writing: still nothing left.
    from PIL import Image

    Image.new("RGB", (8, 8)).save(frames[0], format="JPEG")
    assert builder.main(["--data", str(data), "--out", str(tmp_path / "b")]) == 1
    assert "expected a 32x32 RGB JPEG" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()  # not even the empty dataset folders


def test_main_builds_once_then_needs_overwrite(tmp_path, capsys):
    data = _write(tmp_path, takes=scene_fixture.DEFAULT_TAKES[1:2])
    out = tmp_path / "tfds"
    assert builder.main(["--data", str(data), "--out", str(out), "--seed", "1"]) == 0
    assert "12 examples" in capsys.readouterr().out
    assert builder.main(["--data", str(data), "--out", str(out), "--seed", "1"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert builder.main(["--data", str(data), "--out", str(out), "--seed", "1", "--overwrite"]) == 0
    path = out / "slap_scenes" / "seed1" / "1.0.0"
    assert (path / TASK_TABLE).is_file()
    assert sorted(p.name for p in out.iterdir()) == ["slap_scenes"]  # no staging left
    # A rebuild that fails part-way keeps the old dataset.
    from PIL import Image

    frame = next((data / "scenes" / scene_fixture.DEFAULT_TAKES[1][0] / "frames").iterdir())
    Image.new("RGB", (8, 8)).save(frame, format="JPEG")
    before = sorted(p.name for p in path.iterdir())
    assert builder.main(["--data", str(data), "--out", str(out), "--seed", "1", "--overwrite"]) == 1
    assert sorted(p.name for p in path.iterdir()) == before
    assert sorted(p.name for p in out.iterdir()) == ["slap_scenes"]
    assert len(tfds.builder_from_directory(str(path)).as_data_source(split="train")) == 12
