"""Headings in the data: prepare's fit, scene.json `heading`, TFDS `target_heading`.

One generated take in the real Ego-Exo4D layout (tests/egoexo_fixture.py's generator): task 401
is done at A facing pi - 0.1 (the head sways +-0.3 rad, so its yaws wrap across +-pi) and at B,
4 m away, facing 1.0 (two modes); task 402 at C facing -2.0. The fits are compared with the
generator's own camera yaws and facings, not with prepare's poses.
"""

from __future__ import annotations

import copy
import json

import egoexo_fixture as fx
import numpy as np
import pytest
import scene_fixture
import tensorflow_datasets as tfds

from data_pipeline import builder, prepare
from data_pipeline import egoexo_writer as writer
from data_pipeline.scene import check_scene, load_scenes
from slapjax import data_cache as dc
from slapjax import geometry, headings
from slapjax import input_pipeline as ip

FPS = 10.0
A, B, C = (0.0, 0.0), (4.0, 0.0), (0.0, 3.0)
FACING = {0: np.pi - 0.1, 2: 1.0, 4: -2.0}  # phase -> the stand's facing
PHASES = [  # (kind, frames, spot)
    ("stand", 40, A), ("walk", 15, None), ("stand", 30, B), ("walk", 15, None),
    ("stand", 30, C),
]  # fmt: skip
TAKE = "headings_k1_1"
ONE = {"process_index": 0, "process_count": 1}


def _segment(phase: int) -> tuple[float, float]:
    return fx.phase_segment(PHASES, phase, FPS)


SEGMENTS = [  # (start, end, step_unique_id, step_id, name, description)
    (*_segment(0), 401, 1, "Stir the pot", "stir it"),
    (*_segment(2), 401, 1, "Stir the pot", "stir it over there"),
    (*_segment(4), 402, 2, "Wipe the table", "wipe it"),
]
TASK_PHASES = {"401": (0, 2), "402": (4,)}


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    root = tmp_path_factory.mktemp("egoexo_headings")
    phases = [
        fx._stand(n, spot, FACING[k]) if kind == "stand" else fx._walk(n)
        for k, (kind, n, spot) in enumerate(PHASES)
    ]
    take = fx._make_take(
        TAKE, "00000000-0000-4000-8000-0000000000bb", FPS, phases, SEGMENTS, fx.CLOCK_START_S
    )
    writer.write_dataset(root, [take.spec])
    return root, take


def _prepare(root, out, *flags) -> dict:
    argv = ["--root", str(root), "--out", str(out), "--image-size", "32", "--frame-stride", "2"]
    assert prepare.main([*argv, "--min-still-frames", "5", *flags]) == 0
    return json.loads((out / "scenes" / TAKE / "scene.json").read_text())


@pytest.fixture(scope="module")
def prepared(truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared_headings")
    return out, _prepare(truth[0], out)


def _true_yaws(take, phases) -> np.ndarray:
    """The generator's camera yaw of every still frame inside the phases' segments."""
    out = []
    for phase in phases:
        start, end = _segment(phase)
        for i, t in enumerate(take.frame_time_s):
            if start <= i / FPS <= end and take.still(i):
                out.append(take.rgb_pose(t)[1])
    return np.array(out)


def _close(heading, mean, kappa, kappa_rtol=0.05):
    # The trajectory's nearest sample (200 Hz) is up to 2.5 ms off a frame: about 0.002 rad of
    # yaw at the sway's fastest; kappa of a 0.3 rad sway moves a few percent with that.
    assert abs(headings.wrap(heading["mean"] - mean)) < 0.01, (heading, mean)
    assert heading["kappa"] == pytest.approx(kappa, rel=kappa_rtol), (heading, kappa)


def test_prepare_fits_task_and_mode_headings(truth, prepared):
    _, take = truth
    _, scene = prepared
    tasks = {t["id"]: t for t in scene["tasks"]}
    for tid, phases in TASK_PHASES.items():
        task = tasks[tid]
        _close(task["heading"], *headings.fit(_true_yaws(take, phases)))
        assert -np.pi < task["heading"]["mean"] <= np.pi
        # One mode per stand (A and B are 4 m apart), each facing its own way.
        assert len(task["modes"]) == len(phases)
        for mode in task["modes"]:
            phase = min(phases, key=lambda p: abs(_segment(p)[0] - mode["segments"][0][0]))
            _close(mode["heading"], *headings.fit(_true_yaws(take, [phase])))
            # The sway is symmetric about the facing.
            assert abs(headings.wrap(mode["heading"]["mean"] - FACING[phase])) < 0.05
    # Two facings 2 rad apart pooled: far less concentrated than either.
    pooled, modes = tasks["401"]["heading"]["kappa"], tasks["401"]["modes"]
    assert pooled < 0.25 * min(m["heading"]["kappa"] for m in modes)
    # Near +-pi the yaws wrap: a naive mean of the wrapped yaws is nowhere near the facing.
    yaws = headings.wrap(_true_yaws(take, [0]))
    assert yaws.min() < -3.0 and yaws.max() > 3.0
    assert abs(headings.wrap(np.mean(yaws) - FACING[0])) > 1.0


def test_prepare_still_is_deterministic_and_images_all_keeps_the_headings(
    truth, prepared, tmp_path
):
    out, scene = prepared
    again = _prepare(truth[0], tmp_path / "again")
    assert (tmp_path / "again" / "scenes" / TAKE / "scene.json").read_bytes() == (
        out / "scenes" / TAKE / "scene.json"
    ).read_bytes()
    every = _prepare(truth[0], tmp_path / "all", "--images", "all")
    assert len(every["frames"]) > len(again["frames"])
    # Fitted to the still frames either way.
    for a, b in zip(every["tasks"], scene["tasks"], strict=True):
        assert a["heading"] == b["heading"] and a["modes"] == b["modes"]


def _broken(scene, edit):
    scene = copy.deepcopy(scene)
    edit(scene)
    return scene


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: s["tasks"][0]["heading"].pop("kappa"), "tasks[0].heading must be an object"),
        (lambda s: s["tasks"][0].update(heading=1.0), "tasks[0].heading must be an object"),
        (lambda s: s["tasks"][1]["heading"].update(kappa=-1.0), "tasks[1].heading.kappa"),
        (lambda s: s["tasks"][1]["heading"].update(kappa=float("inf")), "tasks[1].heading.kappa"),
        (lambda s: s["tasks"][0]["heading"].update(mean=4.0), "tasks[0].heading.mean"),
        (lambda s: s["tasks"][0]["heading"].update(mean="north"), "tasks[0].heading.mean"),
        (
            lambda s: s["tasks"][0]["modes"][1]["heading"].update(kappa=None),
            "tasks[0].modes[1].heading.kappa",
        ),
        (
            lambda s: s["tasks"][0]["modes"][1].pop("heading"),
            "tasks[0].modes[1].heading: missing, but the task has a heading",
        ),
        (
            lambda s: s["tasks"][1].pop("heading"),
            "tasks[1].modes[0].heading: present, but the task has no heading",
        ),
    ],
)
def test_malformed_headings_are_named(prepared, edit, message):
    out, scene = prepared
    path = out / "scenes" / TAKE / "scene.json"
    problems = check_scene(_broken(scene, edit), path)
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{path}: ") and message in problems[0], problems


def test_scenes_without_headings_are_valid(prepared):
    out, scene = prepared
    path = out / "scenes" / TAKE / "scene.json"
    assert check_scene(scene, path) == []

    def strip(s):
        for t in s["tasks"]:
            t.pop("heading")
            for m in t["modes"]:
                m.pop("heading")

    assert check_scene(_broken(scene, strip), path) == []


# ---------------------------------------------------------------------------
# The dataset
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(prepared, tmp_path_factory):
    out, _ = prepared
    path = builder.build(out, tmp_path_factory.mktemp("headings_tfds"), seed=0)
    return path, load_scenes(out)[0]


def _read_all(path):
    source = tfds.builder_from_directory(str(path)).as_data_source(split="train")
    return [source[i] for i in range(len(source))]


def _ego_yaw(world_yaw, frame):
    """The direction at `world_yaw` seen from the frame: through geometry.world_to_ego."""
    origin = np.array(frame["position"])
    ahead = origin + np.array([np.cos(world_yaw), np.sin(world_yaw), 0.0])
    p = geometry.world_to_ego(ahead, origin, frame["yaw"])
    return np.arctan2(p[1], p[0])


# float32 keeps an angle of |a| <= pi to within pi * 2^-24 (about 2e-7 rad).
_F32_ANGLE = np.pi * 2.0**-23


def test_target_headings_are_the_scenes_headings_in_each_image_frame(dataset):
    path, scene = dataset
    table = ip.load_task_table(path)
    T, K = table["num_targets"], table["num_modes"]
    examples = _read_all(path)
    assert len(examples) == len(scene["frames"])
    by_index = {f["index"]: f for f in scene["frames"]}
    tasks = scene["tasks"]
    for ex in examples:
        frame = by_index[ex["frame_index"]]
        got, got_modes = ex["target_heading"], ex["target_mode_heading"]
        assert got.shape == (T, 2) and got.dtype == np.float32
        assert got_modes.shape == (T, K, 2) and got_modes.dtype == np.float32
        for k, task in enumerate(tasks):
            want = _ego_yaw(task["heading"]["mean"], frame)
            assert abs(headings.wrap(got[k, 0] - want)) < _F32_ANGLE
            assert got[k, 1] == np.float32(task["heading"]["kappa"])
            for j in range(K):
                if j < len(task["modes"]):
                    mode = task["modes"][j]["heading"]
                    want = _ego_yaw(mode["mean"], frame)
                    assert abs(headings.wrap(got_modes[k, j, 0] - want)) < _F32_ANGLE
                    assert got_modes[k, j, 1] == np.float32(mode["kappa"])
                else:  # a padding mode
                    np.testing.assert_array_equal(got_modes[k, j], [0, 0])
        np.testing.assert_array_equal(got[len(tasks) :], 0)
        np.testing.assert_array_equal(got_modes[len(tasks) :], 0)
    # A view turned by theta sees the heading shifted by -theta: across the take's images the
    # ego heading plus the image's yaw is one world heading.
    world = [headings.to_world(ex["target_heading"][0, 0], ex["yaw"]) for ex in examples]
    assert np.abs(headings.wrap(np.array(world) - tasks[0]["heading"]["mean"])).max() < 1e-5
    yaws = np.array([ex["yaw"] for ex in examples])
    assert np.ptp(yaws) > 1.0  # the images face many ways, so this says something
    # tasks.json keeps the world-frame headings.
    for row, task in zip(table["tasks"], tasks, strict=True):
        assert row["heading"] == task["heading"]
        assert [m["heading"] for m in row["modes"]] == [m["heading"] for m in task["modes"]]


def test_batches_and_cache_carry_the_headings(dataset):
    path, _ = dataset
    assert ip.has_headings(path) and ip.has_modes(path)
    T, K = ip.load_task_table(path)["num_targets"], ip.load_task_table(path)["num_modes"]
    batch = next(iter(ip.make_train_loader(path, batch_size=4, seed=0, **ONE)))
    assert batch["target_heading"].shape == (4, T, 2)
    assert batch["target_mode_heading"].shape == (4, T, K, 2)
    assert batch["target_heading"].dtype == np.float32
    rows = ip.decode_examples(path, batch["example_index"])
    for key in ip.HEADING_FEATURES:
        np.testing.assert_array_equal(batch[key], rows[key])
    n = len(ip.select_examples(path))
    last = list(ip.make_eval_loader(path, batch_size=n + 3, **ONE))[-1]
    pad = ~last["valid"]
    assert pad.sum() == 3
    np.testing.assert_array_equal(last["target_heading"][pad], 0)
    np.testing.assert_array_equal(last["target_mode_heading"][pad], 0)
    assert set(ip.HEADING_FEATURES) <= set(dc.features(path))
    cached = next(
        dc.make_cached_loader(path, mode="host", batch_size=4, seed=0, budget_gb=1, **ONE)
    )
    rows = ip.decode_examples(path, cached["example_index"])
    for key in ip.HEADING_FEATURES:
        np.testing.assert_array_equal(cached[key], rows[key])
    # The device cache's step batch keeps them (a host batch goes through
    # train_step.device_batch, which takes what the model reads).
    it = dc.make_cached_loader(path, mode="device", batch_size=4, seed=0, budget_gb=1)
    assert set(ip.HEADING_FEATURES) <= set(dc.step_batch(next(it)))


@pytest.fixture(scope="module")
def old_dataset(tmp_path_factory):
    """The scene fixture's scenes: written before headings, they have none."""
    root = tmp_path_factory.mktemp("before_headings")
    scene_fixture.write_scenes(root / "data")
    return builder.build(root / "data", root / "tfds", seed=0)


def test_a_dataset_without_headings_loads_as_before(old_dataset, dataset):
    path = old_dataset
    assert not ip.has_headings(path)
    info = tfds.builder_from_directory(str(path)).info
    assert not set(ip.HEADING_FEATURES) & set(info.features)
    assert all("heading" not in t for t in ip.load_task_table(path)["tasks"])
    batch = next(iter(ip.make_train_loader(path, batch_size=4, seed=0, **ONE)))
    assert not set(ip.HEADING_FEATURES) & set(batch)
    assert not set(ip.HEADING_FEATURES) & set(ip.example_metadata(path))
    assert not set(ip.HEADING_FEATURES) & set(dc.features(path))
    # The cache's size estimate is what a decoded example of its features holds, with the
    # heading slots and without.
    for p in (path, dataset[0]):
        row = ip.decode_examples(p, np.array([0]), features=dc.features(p))
        assert dc.example_bytes(p) == sum(v.nbytes for v in row.values())


def test_a_build_mixing_scenes_with_and_without_headings_leaves_them_out(
    prepared, tmp_path, caplog
):
    out, _ = prepared
    scene_fixture.write_scenes(tmp_path / "old")
    path = builder.build([out, tmp_path / "old"], tmp_path / "tfds", seed=0)
    assert not ip.has_headings(path) and ip.has_modes(path)
    table = ip.load_task_table(path)
    assert not any("heading" in t or "heading" in t["modes"][0] for t in table["tasks"])
    assert "without a heading" in caplog.text


def test_datasets_with_and_without_headings_train(dataset, old_dataset, tmp_path):
    """The trainer takes batches with the heading fields (model.heading off) and without."""
    import run_fixture

    from slapjax import train

    for name, path in (("with", dataset[0]), ("without", old_dataset)):
        config = run_fixture.tiny_config(path, "train.batch_size=4")
        workdir = tmp_path / name
        train.train_and_evaluate(config, str(workdir), stop_after=2, progress=False)
        losses = run_fixture.losses(workdir)
        assert losses and all(np.isfinite(losses)), (name, losses)
