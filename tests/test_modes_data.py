"""Mixture regions in the data: prepare's mode fit, scene.json `modes`, TFDS `target_modes`.

One generated take in the real Ego-Exo4D layout (tests/egoexo_fixture.py's generator) with
known stations: task 301 is done at A (40 still frames), at B (20) and at C, 0.36 m from A
(20); task 302 at D (24), then during a walk (no still frame: no visit), at E (12) and at F
(8), 1.6 m from E; task 303 only at B. Every check compares with those stations and frame
counts, not with the code's own fit.
"""

from __future__ import annotations

import copy
import json
import pathlib

import egoexo_fixture as fx
import numpy as np
import pytest
import scene_fixture
import tensorflow_datasets as tfds

from data_pipeline import builder, prepare
from data_pipeline import egoexo_writer as writer
from data_pipeline.scene import SceneError, check_scene, load_scenes
from slapjax import data_cache as dc
from slapjax import input_pipeline as ip
from slapjax import regions

FPS = 10.0
A, B, C, D, E, F = (0.0, 0.0), (3.0, 0.0), (0.3, 0.2), (0.0, 3.0), (3.0, 3.0), (4.5, 3.5)
PHASES = [  # (kind, frames, spot)
    ("stand", 40, A), ("walk", 15, None), ("stand", 20, B), ("walk", 15, None),
    ("stand", 20, C), ("walk", 15, None), ("stand", 24, D), ("walk", 15, None),
    ("stand", 12, E), ("walk", 15, None), ("stand", 8, F),
]  # fmt: skip
TAKE = "modes_k1_1"
ONE = {"process_index": 0, "process_count": 1}


def _segment(phase: int) -> tuple[float, float]:
    return fx.phase_segment(PHASES, phase, FPS)


SEG = {k: _segment(k) for k in range(len(PHASES))}
SEGMENTS = [  # (start, end, step_unique_id, step_id, name, description)
    (*SEG[0], 301, 1, "Wash the plate", "wash it at the sink"),
    (*SEG[2], 301, 1, "Wash the plate", "wash it at the other sink"),
    (*SEG[4], 301, 1, "Wash the plate", "wash it again"),
    (*SEG[2], 303, 3, "Dry the plate", "dry it"),
    (*SEG[6], 302, 2, "Throw away", "bin the peel"),
    (SEG[7][0] + 0.3, SEG[7][1] - 0.3, 302, 2, "Throw away", "while walking"),
    (*SEG[8], 302, 2, "Throw away", "the second bin"),
    (*SEG[10], 302, 2, "Throw away", "the third bin"),
]


def _write_take(root: pathlib.Path) -> None:
    phases = [
        fx._stand(n, spot, 0.5) if kind == "stand" else fx._walk(n) for kind, n, spot in PHASES
    ]
    truth = fx._make_take(
        TAKE, "00000000-0000-4000-8000-0000000000aa", FPS, phases, SEGMENTS, fx.CLOCK_START_S
    )
    for i, t in enumerate(truth.frame_time_s):  # the generator's promise: still means standing
        assert (np.linalg.norm(truth.device_velocity(t)) < 0.1) == truth.still(i)
    writer.write_dataset(root, [truth.spec])


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("egoexo_modes")
    _write_take(root)
    return root


def _prepare(root, out, *flags) -> dict:
    argv = ["--root", str(root), "--out", str(out), "--image-size", "32", "--frame-stride", "2"]
    assert prepare.main([*argv, "--min-still-frames", "5", *flags]) == 0
    scene = json.loads((out / "scenes" / TAKE / "scene.json").read_text())
    return {t["id"]: t for t in scene["tasks"]}


@pytest.fixture(scope="module")
def prepared(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared_modes")
    return out, _prepare(root, out)


def _pooled(*stations) -> np.ndarray:
    """The mean head position of stations [(spot, frames), ...]."""
    xy = sum(np.array(s) * n for s, n in stations) / sum(n for _, n in stations)
    return np.array([*xy, fx.HEAD_HEIGHT])


def _spread(*stations) -> float:
    """The sigma of the stations' frames (the sway, a few mm, left out), floored as fitted."""
    mean, total = _pooled(*stations)[:2], sum(n for _, n in stations)
    d2 = sum(n * np.sum((np.array(s) - mean) ** 2) for s, n in stations) / total
    return max(float(np.sqrt(d2 / 2)), regions.SIGMA_FLOOR)


def _check_modes(task, want):
    """`want`: [(weight, stations [(spot, frames)], [phase of each segment])], heaviest first."""
    got = task["modes"]
    assert len(got) == len(want), [m["weight"] for m in got]
    for mode, (weight, stations, phases) in zip(got, want, strict=True):
        assert abs(mode["weight"] - weight) < 0.02, (mode["weight"], weight)
        # The head sways 8 mm around its station and the RGB camera sits off the device.
        mean = _pooled(*stations)
        assert np.linalg.norm(np.array(mode["mean"]) - mean) < 0.02, (mode["mean"], mean)
        assert abs(mode["sigma"] - _spread(*stations)) < 0.01, (mode["sigma"], stations)
        np.testing.assert_allclose(mode["segments"], [SEG[p] for p in phases], atol=1e-9)
    assert abs(sum(m["weight"] for m in got) - 1.0) < 1e-9


def test_prepare_recovers_the_known_modes(prepared):
    _, tasks = prepared
    # A and C are 0.36 m apart (< --mode-radius 0.5): one mode of 60 of 80 still frames.
    _check_modes(tasks["301"], [(0.75, [(A, 40), (C, 20)], [0, 4]), (0.25, [(B, 1)], [2])])
    # The walking segment has no still frame, so it is no visit.
    _check_modes(
        tasks["302"],
        [
            (24 / 44, [(D, 1)], [6]),
            (12 / 44, [(E, 1)], [8]),
            (8 / 44, [(F, 1)], [10]),
        ],
    )
    # One visit: the mode is the task's region itself.
    (mode,) = tasks["303"]["modes"]
    assert mode["weight"] == 1.0
    assert mode["mean"] == tasks["303"]["mean"] and mode["sigma"] == tasks["303"]["sigma"]


def test_the_single_region_is_unchanged(prepared):
    """mean/sigma are the moment-matched fit of all the task's still frames, as before."""
    _, tasks = prepared
    t = tasks["301"]
    assert list(t)[-1] == "modes"  # the older fields keep their place
    assert t["num_still_frames"] == 80
    np.testing.assert_allclose(t["mean"], _pooled((A, 40), (B, 20), (C, 20)), atol=0.02)
    moments = regions.mixture_moments(
        *(np.array([m[k] for m in t["modes"]]) for k in ("weight", "mean", "sigma"))
    )
    np.testing.assert_allclose(moments[0], t["mean"], atol=1e-9)
    # sigma: up to the floor that lifts B's one-station sigma (~6 mm of sway) to 2 cm.
    np.testing.assert_allclose(moments[1], t["sigma"], atol=1e-3)


@pytest.mark.parametrize(
    "flags, task, want",
    [
        # A radius below A-C's 0.36 m keeps them apart.
        (
            ["--mode-radius", "0.3"],
            "301",
            [
                (0.5, [(A, 1)], [0]),
                (0.25, [(B, 1)], [2]),
                (0.25, [(C, 1)], [4]),
            ],
        ),
        # Two modes at most: F, the lightest, goes into E, its nearest.
        (
            ["--max-modes", "2"],
            "302",
            [(24 / 44, [(D, 1)], [6]), (20 / 44, [(E, 12), (F, 8)], [8, 10])],
        ),
        # A radius wider than the kitchen: one mode, the single region.
        (["--mode-radius", "10"], "302", [(1.0, [(D, 24), (E, 12), (F, 8)], [6, 8, 10])]),
    ],
)
def test_mode_flags(root, tmp_path, flags, task, want):
    tasks = _prepare(root, tmp_path, *flags)
    _check_modes(tasks[task], want)
    if len(want) == 1:  # one mode is the single region, fitted to the same frames
        (mode,) = tasks[task]["modes"]
        np.testing.assert_allclose(mode["mean"], tasks[task]["mean"], atol=1e-12)
        np.testing.assert_allclose(mode["sigma"], tasks[task]["sigma"], rtol=1e-12)


@pytest.mark.parametrize(
    "flag, value, words",
    [
        ("--max-modes", "0", "--max-modes must be a positive integer"),
        ("--mode-radius", "-1", "--mode-radius must be a number >= 0"),
        ("--mode-radius", "nan", "--mode-radius must be a number >= 0"),
        ("--mode-radius", "inf", "--mode-radius must be finite"),
    ],
)
def test_bad_mode_flags(root, tmp_path, capsys, flag, value, words):
    argv = ["--root", str(root), "--out", str(tmp_path / "out"), flag, value]
    assert prepare.main(argv) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_help_describes_the_mode_flags(capsys):
    with pytest.raises(SystemExit):
        prepare.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--mode-radius M" in text and "within M metres" in text and "default 0.5" in text
    assert "--max-modes K" in text and "lightest is merged into the nearest" in text


# ---------------------------------------------------------------------------
# scene.json validation
# ---------------------------------------------------------------------------


def _scene_path(out) -> pathlib.Path:
    return out / "scenes" / TAKE / "scene.json"


def _broken(scene, edit):
    scene = copy.deepcopy(scene)
    edit(scene["tasks"][0]["modes"])
    return scene


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m[1].update(weight=0.0), "tasks[0].modes[1].weight must be a positive"),
        (lambda m: m[0].update(weight=0.7), "tasks[0].modes: the weights sum to 0.95"),
        (lambda m: m[0].update(sigma=0), "tasks[0].modes[0].sigma must be a positive"),
        (lambda m: m[0].update(mean=[1.0, 2.0]), "tasks[0].modes[0].mean must be 3 finite"),
        (lambda m: m[1].update(mean=[1.0, float("nan"), 0.0]), "tasks[0].modes[1].mean must"),
        (lambda m: m[0].pop("sigma"), "tasks[0].modes[0] is missing sigma"),
        (lambda m: m.clear(), "tasks[0].modes must be a non-empty list"),
        (lambda m: m[0].update(segments=[[1.0]]), "tasks[0].modes[0].segments must be"),
    ],
)
def test_malformed_modes_are_named(prepared, edit, message):
    out, _ = prepared
    path = _scene_path(out)
    scene = json.loads(path.read_text())
    assert check_scene(scene, path) == []
    problems = check_scene(_broken(scene, edit), path)
    assert len(problems) == 1 and message in problems[0] and str(path) in problems[0]


def test_scenes_with_and_without_modes_are_valid(prepared):
    out, _ = prepared
    path = _scene_path(out)
    scene = json.loads(path.read_text())
    for t in scene["tasks"]:
        t.pop("modes")
    assert check_scene(scene, path) == []
    # Weights that sum to 1 within 1e-6 (rounded JSON) pass.
    scene = json.loads(path.read_text())
    scene["tasks"][0]["modes"][0]["weight"] += 5e-7
    assert check_scene(scene, path) == []


# ---------------------------------------------------------------------------
# TFDS target_modes
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(prepared, tmp_path_factory):
    """The prepared take (with modes) and the scene fixture's three (older scenes, without
    modes, up to 5 tasks: the prepared take's 3 tasks get padded slots) in one build."""
    out, _ = prepared
    root = tmp_path_factory.mktemp("modes_tfds")
    scene_fixture.write_scenes(root / "old_scenes")
    path = builder.build([out, root / "old_scenes"], root / "tfds", seed=0)
    return path, {s["take_name"]: s for s in load_scenes([out, root / "old_scenes"])}


def _read_all(path):
    source = tfds.builder_from_directory(str(path)).as_data_source(split="train")
    return [source[i] for i in range(len(source))]


def test_target_modes_are_the_world_modes_in_each_image_frame(dataset):
    path, scenes = dataset
    table = ip.load_task_table(path)
    K, T = table["num_modes"], table["num_targets"]
    assert (K, T) == (3, 5)
    examples = _read_all(path)
    takes = set()
    for ex in examples:
        scene = scenes[ex["take_name"].decode()]
        takes.add(scene["take_name"])
        frame = next(f for f in scene["frames"] if f["index"] == ex["frame_index"])
        modes, mask = ex["target_modes"], ex["target_mode_mask"]
        assert modes.shape == (T, K, 5) and modes.dtype == np.float32
        assert mask.shape == (T, K) and mask.dtype == np.bool_
        for k in range(T):
            if k >= len(scene["tasks"]):  # a padded slot: no mode; weight 0, mean 0, sigma 1
                assert not mask[k].any()
                np.testing.assert_array_equal(modes[k], np.tile([0, 0, 0, 0, 1], (K, 1)))
                continue
            task = scene["tasks"][k]
            world = task.get("modes") or [{"weight": 1.0, "mean": task["mean"],
                                           "sigma": task["sigma"]}]  # fmt: skip
            n = len(world)
            np.testing.assert_array_equal(mask[k], np.arange(K) < n)
            mean, sigma = regions.region_to_ego(
                np.array([m["mean"] for m in world]),
                np.array([m["sigma"] for m in world]),
                np.array(frame["position"]),
                frame["yaw"],
            )
            np.testing.assert_allclose(modes[k, :n, 0], [m["weight"] for m in world], rtol=1e-6)
            np.testing.assert_allclose(modes[k, :n, 1:4], mean, atol=1e-5)
            np.testing.assert_allclose(modes[k, :n, 4], sigma, rtol=1e-6)
            # Padding modes: weight 0, the slot's own target.
            assert (modes[k, n:, 0] == 0).all()
            np.testing.assert_array_equal(
                modes[k, n:, 1:4], np.broadcast_to(ex["target_mean"][k], (K - n, 3))
            )
            np.testing.assert_array_equal(modes[k, n:, 4], ex["target_sigma"][k])
            if n == 1:  # one mode: exactly the single target
                np.testing.assert_array_equal(modes[k, 0, 1:4], ex["target_mean"][k])
    assert takes == set(scenes)


def test_task_table_records_the_modes(dataset):
    path, scenes = dataset
    table = ip.load_task_table(path)
    assert list(table).index("num_modes") == list(table).index("num_targets") + 1
    by_id = {(t["take_name"], t["task_id"]): t for t in table["tasks"]}
    for task in scenes[TAKE]["tasks"]:
        want = [{k: m[k] for k in ("weight", "mean", "sigma")} for m in task["modes"]]
        assert by_id[TAKE, task["id"]]["modes"] == want
    old = scenes[scene_fixture.DEFAULT_TAKES[0][0]]["tasks"][0]
    row = by_id[scene_fixture.DEFAULT_TAKES[0][0], old["id"]]
    assert row["modes"] == [{"weight": 1.0, "mean": old["mean"], "sigma": old["sigma"]}]
    assert "K=3" in builder.summary_line(path)


def test_max_modes_of_the_build(prepared, tmp_path, capsys):
    out, _ = prepared
    path = builder.build(out, tmp_path / "k4", max_modes=4)
    ex = _read_all(path)[0]
    assert ex["target_modes"].shape == (3, 4, 5) and ip.load_task_table(path)["num_modes"] == 4
    # Task 302 has 3 modes: K = 2 cannot hold them, and says which scene and task.
    with pytest.raises(
        SceneError, match=r"scene\.json: tasks\[2\]\.modes \(task '302'\) has 3 modes"
    ):
        builder.build(out, tmp_path / "k2", max_modes=2)
    assert not (tmp_path / "k2").exists()
    args = ["build", "--data", str(out), "--out", str(tmp_path / "k2"), "--max-modes", "2"]
    assert builder.main(args) == 1
    assert "build with --max-modes 3" in capsys.readouterr().err
    with pytest.raises(ValueError, match="max_modes must be a positive integer"):
        builder.build(out, tmp_path / "k0", max_modes=0)


# ---------------------------------------------------------------------------
# Batches, the cache, and datasets built before modes
# ---------------------------------------------------------------------------


def test_batches_and_cache_carry_the_modes(dataset):
    path, _ = dataset
    assert ip.has_modes(path)
    batch = next(iter(ip.make_train_loader(path, batch_size=4, seed=0, **ONE)))
    assert batch["target_modes"].shape == (4, 5, 3, 5) and batch["target_mode_mask"].shape == (
        4,
        5,
        3,
    )
    # The eval loader's padding rows: no mode, finite values.
    n = len(ip.select_examples(path))
    last = list(ip.make_eval_loader(path, batch_size=n + 3, **ONE))[-1]
    pad = ~last["valid"]
    assert pad.sum() == 3 and not last["target_mode_mask"][pad].any()
    np.testing.assert_array_equal(last["target_modes"][pad], np.tile([0, 0, 0, 0, 1], (3, 5, 3, 1)))
    assert set(dc.features(path)) == {*dc.FEATURES, *ip.MODE_FEATURES}
    cached = next(
        dc.make_cached_loader(path, mode="host", batch_size=4, seed=0, budget_gb=1, **ONE)
    )
    rows = ip.decode_examples(path, cached["example_index"])
    for key in ip.MODE_FEATURES:
        np.testing.assert_array_equal(cached[key], rows[key])
    assert set(ip.MODE_FEATURES) <= set(dc.step_batch(cached))


class _BeforeModes(builder.SlapScenes):
    """The builder as it was before mixture regions: no mode features, no num_modes."""

    def _info(self):
        info = super()._info()
        features = {k: v for k, v in info.features.items() if k not in ip.MODE_FEATURES}
        metadata = tfds.core.MetadataDict(
            {k: v for k, v in info.metadata.items() if k != "num_modes"}
        )
        return tfds.core.DatasetInfo(
            builder=self, features=tfds.features.FeaturesDict(features), metadata=metadata
        )

    def _split_generators(self, dl_manager):
        path = pathlib.Path(str(self.data_path)) / ip.TASK_TABLE
        path.write_text(json.dumps(self._plan.table, indent=1))
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for key, ex in super()._generate_examples():
            yield key, {k: v for k, v in ex.items() if k not in ip.MODE_FEATURES}


@pytest.fixture(scope="module")
def old_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("before_modes")
    scene_fixture.write_scenes(root / "data")
    b = _BeforeModes(scenes_dir=root / "data", data_dir=root / "tfds")
    builder._prepare(b)
    return pathlib.Path(str(b.data_path))


def test_a_dataset_without_modes_still_loads(old_dataset, dataset):
    path = old_dataset
    assert not ip.has_modes(path) and "num_modes" not in ip.load_task_table(path)
    batch = next(iter(ip.make_train_loader(path, batch_size=4, seed=0, **ONE)))
    assert not set(ip.MODE_FEATURES) & set(batch)
    last = list(ip.make_eval_loader(path, batch_size=7, **ONE))[-1]
    assert not set(ip.MODE_FEATURES) & set(last)
    assert not set(ip.MODE_FEATURES) & set(ip.example_metadata(path))
    assert dc.features(path) == dc.FEATURES
    # The cache's size estimate counts the mode slots only where there are some.
    table = ip.load_task_table(dataset[0])
    assert dc.example_bytes(dataset[0]) - dc.example_bytes(path) == 5 * 3 * 21
    assert table["num_targets"] == ip.load_task_table(path)["num_targets"] == 5
    for mode in ("host", "device"):
        kw = ONE if mode == "host" else {}
        it = dc.make_cached_loader(path, mode=mode, batch_size=4, seed=0, budget_gb=1, **kw)
        got = dc.step_batch(next(it))
        assert {"target_mean", "target_sigma", "pair_mask"} <= set(got)
        assert not set(ip.MODE_FEATURES) & set(got)
