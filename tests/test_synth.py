"""The synthetic kitchens: determinism, the reader reads them, regions land on the stations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_pipeline import prepare
from data_pipeline.scene import POSE_RGB
from data_pipeline.synth import dataset
from slapjax.sim import ground_truth, language, motion, world
from slapjax.sim.render import render_view

TINY = dict(
    kitchens=2,
    takes_per_kitchen=1,
    seed=3,
    image_size=32,
    fps=10.0,
    keystep_range=(3, 4),
    progress=False,
)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    a = tmp_path_factory.mktemp("synth_a")
    b = tmp_path_factory.mktemp("synth_b")
    dataset.generate(a, **TINY)
    dataset.generate(b, **TINY)
    return a, b


@pytest.fixture(scope="module")
def prepared(roots, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_prepared")
    rc = prepare.main(
        [
            "--root",
            str(roots[0]),
            "--out",
            str(out),
            "--rephrasings",
            str(roots[0] / "rephrasings.json"),
            "--image-size",
            "32",
        ]
    )
    return rc, out


def _files(root):
    names = [
        "takes.json",
        "annotations/keystep_train.json",
        "annotations/keystep_val.json",
        "synth_ground_truth.json",
        "rephrasings.json",
    ]
    names += sorted(str(p.relative_to(root)) for p in root.glob("takes/*/trajectory/*"))
    names += sorted(str(p.relative_to(root)) for p in root.glob("captures/*/timesync.csv"))
    return names


def test_same_seed_same_bytes(roots):
    a, b = roots
    names = _files(a)
    assert any("closed_loop_trajectory.csv" in n for n in names)
    assert names == _files(b)
    for name in names:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_reader_reads_it_without_errors(prepared, capsys):
    rc, out = prepared
    assert rc == 0
    scenes = sorted((out / "scenes").glob("*/scene.json"))
    assert len(scenes) == 2
    for path in scenes:
        scene = json.loads(path.read_text())
        assert scene["pose_source"] == POSE_RGB
        assert scene["stats"]["frames_without_pose"] == 0
        assert scene["tasks"] and not scene["dropped_tasks"]


def test_regions_land_on_station_spots(roots, prepared):
    _, out = prepared
    gt = json.loads((roots[0] / "synth_ground_truth.json").read_text())
    for path in sorted((out / "scenes").glob("*/scene.json")):
        scene = json.loads(path.read_text())
        kitchen = gt["kitchens"][scene["kitchen"]]
        take = kitchen["takes"][scene["take_name"]]
        for task in scene["tasks"]:
            station = kitchen["stations"][take["keysteps"][task["id"]]]
            spot = np.array(station["stand"][:2] + [take["head_height"]])
            err = np.linalg.norm(np.array(task["mean"]) - spot)
            assert err < 0.15, (scene["take_name"], task["description"], err)


def test_frames_differ_between_kitchens_and_reload(roots):
    kitchens = ground_truth.load(roots[0]).kitchens
    assert sorted(kitchens) == ["synth/1001", "synth/1002"]
    T = np.eye(4)
    T[:3, :3] = motion.camera_rotation(0.3, 0.4, 0.0)
    T[:3, 3] = [2.0, 2.0, 1.6]
    views = [render_view(k, T, 32).astype(float) for k in kitchens.values()]
    assert views[0].shape == (32, 32, 3)
    assert np.abs(views[0] - views[1]).mean() > 10
    # The reloaded kitchen renders what the generator rendered.
    original = world.make_kitchen(0, np.random.default_rng([TINY["seed"], 0]))
    again = render_view(original, T, 32).astype(float)
    assert np.abs(again - views[0]).max() <= 2


def test_rephrasings_for_every_keystep(roots):
    reph = json.loads((roots[0] / "rephrasings.json").read_text())
    names = set()
    for split in ("train", "val"):
        doc = json.loads((roots[0] / f"annotations/keystep_{split}.json").read_text())
        for rec in doc["annotations"].values():
            names |= {s["step_name"] for s in rec["segments"]}
    assert names and names <= set(reph)
    for k in language.KEYSTEPS:
        r = reph[k.description]
        assert len(set(r)) >= 5 and k.description not in r


def test_keystep_words_tie_to_stations():
    # Every keystep of a kind shares vocabulary with other keysteps of that kind, so an
    # unseen keystep still looks like its station's seen ones.
    words = lambda s: (
        set(s.lower().replace(",", "").split())
        - {"the", "a", "in", "on", "of", "to", "with", "and", "from", "at", "into", "out", "some"}
    )
    for k in language.KEYSTEPS:
        others = [o for o in language.KEYSTEPS if o.kind == k.kind and o is not k]
        shared = set().union(*(words(o.description) for o in others)) & words(k.description)
        assert shared, k.description
    assert all(
        sum(k.kind == kind for k in language.KEYSTEPS) >= 5 for kind in language.STATION_KINDS
    )


def test_takes_walk_and_stand():
    kitchen = world.make_kitchen(4, np.random.default_rng([0, 4]))
    rng = np.random.default_rng(1)
    steps = motion.draw_steps("noodles", rng)
    assert 6 <= len(steps) <= 12
    assert len({s.keystep.unique_id for s in steps}) < len(steps)  # some keystep repeats
    plan = motion.plan_take(kitchen, steps, rng)
    speed = np.linalg.norm(np.gradient(plan.pos, axis=0) * motion.RATE, axis=-1)
    for start, end, _ in plan.segments:
        inside = (plan.t >= start) & (plan.t <= end)
        assert speed[inside].max() < 0.1
    assert speed.max() > 0.6
    # Working at a counter means looking down at it.
    assert plan.pitch.max() > 0.6
