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
    # A task done in one place: its region's mean is on the station's spot. A task done at two
    # stations (two modes): each segment's still frames are on the spot of its own station.
    _, out = prepared
    gt = json.loads((roots[0] / "synth_ground_truth.json").read_text())
    two_place = 0
    for path in sorted((out / "scenes").glob("*/scene.json")):
        scene = json.loads(path.read_text())
        kitchen = gt["kitchens"][scene["kitchen"]]
        take = kitchen["takes"][scene["take_name"]]
        for task in scene["tasks"]:
            modes = take["modes"][task["id"]]
            if len(modes) == 1:
                station = kitchen["stations"][take["keysteps"][task["id"]]]
                spot = np.array(station["stand"][:2] + [take["head_height"]])
                err = np.linalg.norm(np.array(task["mean"]) - spot)
                assert err < 0.15, (scene["take_name"], task["description"], err)
                continue
            two_place += 1
            for start, end in task["segments"]:
                (truth,) = [
                    s
                    for s in take["segments"]
                    if abs(s["start"] - start) < 0.05 and s["step_unique_id"] == int(task["id"])
                ]
                spot = np.array(kitchen["stations"][truth["station"]]["stand"][:2])
                still = [
                    f["position"][:2]
                    for f in scene["frames"]
                    if start <= f["time_s"] <= end and f["speed"] < 0.1
                ]
                assert still
                err = np.linalg.norm(np.array(still) - spot, axis=-1).max()
                assert err < 0.15, (scene["take_name"], task["description"], truth["station"], err)
            # The moment-matched mean lies between the two spots, far from both.
            spots = [np.array(kitchen["stations"][n]["stand"][:2]) for n in modes]
            mean = np.array(task["mean"][:2])
            assert min(np.linalg.norm(mean - q) for q in spots) > 0.25
    assert two_place, "the fixture should hold a task done at two stations"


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


# ---------------------------------------------------------------------------
# Keysteps done at two stations (issue 16).
# ---------------------------------------------------------------------------


def test_every_activity_has_two_station_keysteps():
    for key, (_, recipe) in language.ACTIVITIES.items():
        two = [language.KEYSTEP_BY_NAME[n] for n in recipe]
        two = [k for k in two if len(k.stations) == 2]
        assert 1 <= len(two) <= 3, (key, [k.name for k in two])
    for k in language.KEYSTEPS:
        assert k.stations[0] == k.kind and len(set(k.stations)) == len(k.stations)
        assert set(k.stations) <= set(language.STATION_KINDS)
        assert len(k.rephrasing_stations) == len(k.rephrasings)
        if len(k.stations) == 1:
            assert set(k.rephrasing_stations) <= {k.kind, None}
            assert k.rephrasings_at(k.kind) == k.rephrasings
            continue
        # Both places are named by some rephrasings, and a rephrasing naming one place is not
        # offered for the other; the description names neither.
        for station in k.stations:
            named = zip(k.rephrasings, k.rephrasing_stations, strict=True)
            own = [r for r, s in named if s == station]
            assert own and set(own) <= set(k.rephrasings_at(station)), (k.name, station)
            other = next(s for s in k.stations if s != station)
            assert not set(own) & set(k.rephrasings_at(other)), (k.name, station)
        places = language.TWO_STATIONS[k.name][1] + language._LOC[k.kind]
        assert not any(place in k.description for place in places if place), k.description


def _draws(activity, n, stations=None):
    return [
        motion.draw_steps(activity, np.random.default_rng([n, i]), stations=stations)
        for i in range(n)
    ]


def test_takes_do_two_station_keysteps_at_both_or_either():
    both = either = 0
    for activity in sorted(language.ACTIVITIES):
        for steps in _draws(activity, 150):
            assert 6 <= len(steps) <= 12
            visits = motion.visits_by_keystep(steps)
            for uid, stations in visits.items():
                keystep = next(s.keystep for s in steps if s.keystep.unique_id == uid)
                assert set(stations) <= set(keystep.stations)
                positions = [i for i, s in enumerate(steps) if s.keystep.unique_id == uid]
                assert np.diff(positions).min(initial=2) >= 2, (activity, keystep.name)
                if len(keystep.stations) == 1:
                    continue
                if len(stations) == 2:
                    both += 1
                    # Done once at each station: two segments of one keystep.
                    assert [steps[i].station for i in positions] == stations
                else:
                    either += 1
                    assert len(positions) <= 2  # once, or repeated there like any step
    share = both / (both + either)
    assert abs(share - motion.BOTH_STATIONS_P) < 0.08, share
    # Which station of the two comes first is drawn: both orders happen.
    firsts = {
        tuple(v)
        for steps in _draws("latte", 150)
        for uid, v in motion.visits_by_keystep(steps).items()
        if len(v) == 2
    }
    assert ("cabinet", "coffee_machine") in firsts and ("coffee_machine", "cabinet") in firsts


def test_a_missing_second_station_falls_back_to_the_first():
    kinds = set(language.STATION_KINDS) - {"table"}
    plates = language.KEYSTEP_BY_NAME["Get the plates"]
    seen = 0
    for steps in _draws("omelette", 80, stations=kinds):
        for step in steps:
            assert step.station != "table"
            seen += step.keystep is plates
    assert seen
    with pytest.raises(ValueError, match="needs stations the kitchen lacks"):
        motion.draw_steps("latte", np.random.default_rng(0), stations={"stove"})


def test_draws_are_deterministic():
    a = [[(s.keystep.unique_id, s.station) for s in steps] for steps in _draws("noodles", 20)]
    b = [[(s.keystep.unique_id, s.station) for s in steps] for steps in _draws("noodles", 20)]
    assert a == b and len({tuple(x) for x in a}) > 10


def test_a_two_station_step_is_done_at_both_spots():
    kitchen = world.make_kitchen(2, np.random.default_rng([0, 2]))
    for i in range(50):
        rng = np.random.default_rng([5, i])
        steps = motion.draw_steps("latte", rng, stations=set(kitchen.stations))
        twice = [u for u, v in motion.visits_by_keystep(steps).items() if len(v) == 2]
        if twice:
            break
    plan = motion.plan_take(kitchen, steps, rng)
    segments = [(start, end, step) for start, end, step in plan.segments]
    for start, end, step in segments:
        # Each segment is still, on its own station's spot.
        pos, *_ = plan.sample(np.linspace(start, end, 20))
        spot = kitchen.stations[step.station].stand
        assert np.linalg.norm(pos[:, :2] - spot, axis=-1).max() < 0.12, step.keystep.name
    uid = twice[0]
    mine = [step.station for _, _, step in segments if step.keystep.unique_id == uid]
    assert len(mine) == 2 and mine[0] != mine[1]


def test_ground_truth_records_the_modes(roots):
    gt = json.loads((roots[0] / "synth_ground_truth.json").read_text())
    assert gt["schema_version"] == ground_truth.SCHEMA_VERSION == 1
    for k in language.KEYSTEPS:
        assert gt["keysteps"][str(k.unique_id)]["stations"] == list(k.stations)
    annotations = {}
    for split in ("train", "val"):
        doc = json.loads((roots[0] / f"annotations/keystep_{split}.json").read_text())
        annotations.update(doc["annotations"])
    truth = ground_truth.load(roots[0])
    two_place = 0
    for key, kitchen in gt["kitchens"].items():
        for name, take in kitchen["takes"].items():
            assert set(take["modes"]) == set(take["keysteps"])
            from_segments = {}
            for seg in take["segments"]:
                stations = from_segments.setdefault(str(seg["step_unique_id"]), [])
                stations += [] if seg["station"] in stations else [seg["station"]]
                # Every segment lies inside a stand at its station.
                assert any(
                    st["station"] == seg["station"]
                    and st["start"] <= seg["start"] < seg["end"]
                    and seg["end"] <= st["end"]
                    for st in take["stands"]
                ), (name, seg)
            assert take["modes"] == from_segments
            for uid, stations in take["modes"].items():
                assert take["keysteps"][uid] == stations[0]
                assert set(stations) <= set(gt["keysteps"][uid]["stations"])
            # The Ego-Exo4D annotation: one segment per visit, the same step_unique_id.
            written = annotations[take["take_uid"]]["segments"]
            for uid, stations in take["modes"].items():
                if len(stations) == 1:
                    continue
                two_place += 1
                mine = [s for s in written if str(s["step_unique_id"]) == uid]
                assert len(mine) == 2 and len({s["step_name"] for s in mine}) == 1
                assert len({s["step_id"] for s in mine}) == 1
                times = sorted(
                    (s["start"], s["end"])
                    for s in take["segments"]
                    if str(s["step_unique_id"]) == uid
                )
                got = sorted((s["start_time"], s["end_time"]) for s in mine)
                assert np.allclose(got, times, atol=1e-3)
            # The loader gives the same, and the modes' true centres are the stands.
            assert truth.take_modes(key, name) == take["modes"]
            spots = truth.mode_spots(key, name)
            for uid, stations in take["modes"].items():
                want = [kitchen["stations"][n]["stand"][:2] for n in stations]
                assert np.allclose(spots[uid][:, :2], want)
                assert np.allclose(spots[uid][:, 2], take["head_height"])
    assert two_place
    assert truth.keystep_stations(language.KEYSTEP_BY_NAME["Get a mug"].unique_id) == [
        "cabinet",
        "coffee_machine",
    ]


def test_old_ground_truth_without_modes_still_loads(roots, tmp_path):
    gt = json.loads((roots[0] / "synth_ground_truth.json").read_text())
    want = {
        (key, name): take["modes"]
        for key, kitchen in gt["kitchens"].items()
        for name, take in kitchen["takes"].items()
    }
    for entry in gt["keysteps"].values():
        del entry["stations"]
    for kitchen in gt["kitchens"].values():
        for take in kitchen["takes"].values():
            del take["modes"]
    (tmp_path / ground_truth.FILE).write_text(json.dumps(gt))
    truth = ground_truth.load(tmp_path)
    for (key, name), modes in want.items():
        assert truth.take_modes(key, name) == modes
    uid = language.KEYSTEP_BY_NAME["Get a mug"].unique_id
    assert truth.keystep_stations(uid) == ["cabinet"]
    with pytest.raises(ground_truth.GroundTruthError, match="no take"):
        truth.take_modes("synth/1001", "nope")
