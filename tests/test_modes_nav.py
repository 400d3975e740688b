"""Navigation and task obstacles with mixture regions: the heaviest reachable mode is the goal
(the rule before, the nearest heavy mode, on request), obstacles bound every mode and leave
out light ones, multi-station tasks succeed at any station, and K = 1 gives what the
unimodal code path gives."""

import functools
import json

import numpy as np
import pytest

from slapjax import geometry, navigation, obstacles
from slapjax.navigation import cli, modes

RES = 0.1


def wall_grid(radius=0.25):
    """A 4 m x 3 m room split by a wall at x = 2 m with a doorway at 1.2 m < y < 2.2 m."""
    occ = np.zeros((30, 40), bool)
    occ[:, 19:21] = True
    occ[12:22, 19:21] = False
    return navigation.grid_from_occupancy(occ, RES, radius)


START = (0.5, 0.5)
BEHIND_WALL = (2.5, 0.5)  # nearer in a straight line, far by path (through the doorway)
SAME_SIDE = (0.5, 2.6)  # farther in a straight line, nearer by path


def test_the_goal_is_the_heaviest_mode_wherever_it_is():
    planner = navigation.Planner(wall_grid())
    assert modes.GOAL_RULE == "heaviest"
    # The heavier mode is behind the wall: it is the goal, far as it is by path.
    k, goal, d = modes.choose_goal(planner, START, [BEHIND_WALL, SAME_SIDE], [0.7, 0.3])
    want = planner.nearest_reachable(START, BEHIND_WALL)
    assert k == 0 and np.array_equal(goal, want[0]) and d == want[1]
    k, _, _ = modes.choose_goal(planner, START, [SAME_SIDE, BEHIND_WALL], [0.45, 0.55])
    assert k == 1
    # Equal weights: the first.
    k, _, _ = modes.choose_goal(planner, START, [BEHIND_WALL, SAME_SIDE], [0.5, 0.5])
    assert k == 0
    # Nothing reachable from a start inside the wall: None.
    assert modes.choose_goal(planner, (2.0, 0.5), [BEHIND_WALL, SAME_SIDE], [0.5, 0.5]) is None
    with pytest.raises(ValueError, match="goal rule"):
        modes.choose_goal(planner, START, [BEHIND_WALL], [1.0], rule="closest")


def test_the_nearest_rule_takes_the_nearest_heavy_mode_by_path_length():
    planner = navigation.Planner(wall_grid())
    choose_goal = functools.partial(modes.choose_goal, rule="nearest")
    dist = planner.distances_from(START)
    straight = [np.linalg.norm(np.subtract(m, START)) for m in (BEHIND_WALL, SAME_SIDE)]
    by_path = [dist[planner.grid.cell(m)] for m in (BEHIND_WALL, SAME_SIDE)]
    assert straight[0] < straight[1] and by_path[0] > by_path[1] + 0.5  # the premise
    # The heavier mode is behind the wall: the nearer (by path) one of weight >= 0.2 wins.
    k, goal, d = choose_goal(planner, START, [BEHIND_WALL, SAME_SIDE], [0.7, 0.3])
    assert k == 1 and np.linalg.norm(goal - SAME_SIDE) < RES and d < RES
    # A light mode next to the start is ignored, whatever its order.
    light = (0.8, 0.6)
    k, goal, _ = choose_goal(planner, START, [light, BEHIND_WALL, SAME_SIDE], [0.1, 0.5, 0.4])
    assert k == 2
    # ... and counts once its weight reaches the threshold.
    k, _, _ = choose_goal(planner, START, [light, BEHIND_WALL, SAME_SIDE], [0.2, 0.4, 0.4])
    assert k == 0
    # No mode heavy enough: the heaviest one.
    k, _, _ = choose_goal(
        planner, START, [light, BEHIND_WALL, SAME_SIDE], [0.1, 0.15, 0.05], min_weight=0.2
    )
    assert k == 1
    # One mode: the reachable cell nearest its mean, as the unimodal goal always was.
    k, goal, d = choose_goal(planner, START, [BEHIND_WALL], [1.0])
    want = planner.nearest_reachable(START, BEHIND_WALL)
    assert k == 0 and np.array_equal(goal, want[0]) and d == want[1]
    # Nothing reachable from a start inside the wall: None.
    assert choose_goal(planner, (2.0, 0.5), [BEHIND_WALL, SAME_SIDE], [0.5, 0.5]) is None


def test_an_unreachable_heavy_mode_is_passed_over():
    occ = np.zeros((30, 40), bool)
    occ[:, 19:21] = True  # no doorway: the right half is cut off
    planner = navigation.Planner(navigation.grid_from_occupancy(occ, RES, 0.25))
    k, goal, _ = modes.choose_goal(planner, START, [BEHIND_WALL, SAME_SIDE], [0.9, 0.1])
    # Both modes have a reachable cell nearest them (left of the wall); the light one is not a
    # goal, so the heavy one's nearest reachable cell (by the wall) is.
    assert k == 0 and goal[0] < 2.0


class FakeRobotModel:
    """Fixed world-frame modes per text, answered in the view's ego frame (pose from render)."""

    def __init__(self, modes_of, k):
        self.modes_of = modes_of  # text -> [(weight, world xyz, sigma)] * k
        self.modes = k
        self.T = None

    def render(self, kitchen, T, size):
        self.T = T
        return np.full((size, size, 3), 128, np.uint8)

    def _regions(self, texts):
        origin, yaw = geometry.ego_frame(self.T)
        w = np.array([[m[0] for m in self.modes_of[t]] for t in texts], np.float32)
        mu = np.array(
            [[geometry.world_to_ego(np.asarray(m[1]), origin, yaw) for m in self.modes_of[t]]
             for t in texts],
            np.float32,
        )  # fmt: skip
        sigma = np.array([[m[2] for m in self.modes_of[t]] for t in texts], np.float32)
        return w[None], mu[None], sigma[None]

    def predict_modes(self, images, texts):
        assert self.modes > 1 and images.shape[0] == 1
        return self._regions(texts)

    def predict(self, images, texts):
        assert self.modes == 1, "a mixture run navigates from predict_modes"
        _, mu, sigma = self._regions(texts)
        return mu[:, :, 0], sigma[:, :, 0]


@pytest.fixture(scope="module")
def kitchen():
    from slapjax.sim import world

    return world.make_kitchen(0, np.random.default_rng(0))


def stand3(kitchen, name):
    """A station's standing spot [x, y, head height]."""
    return np.array([*kitchen.stations[name].stand[:2], 1.6])


def two_stations(kitchen):
    names = sorted(kitchen.stations)
    planner = navigation.Planner(navigation.grid_from_kitchen(kitchen))
    # Two stations far apart, and a start standing at a third one.
    a, b = max(
        ((x, y) for x in names for y in names if x < y),
        key=lambda p: np.linalg.norm(
            np.subtract(kitchen.stations[p[0]].stand[:2], kitchen.stations[p[1]].stand[:2])
        ),
    )
    return planner, a, b, [n for n in names if n not in (a, b)]


def test_a_mixture_robot_goes_to_the_heaviest_mode_and_succeeds_at_either_station(kitchen):
    planner, a, b, others = two_stations(kitchen)
    A, B = (stand3(kitchen, n) for n in (a, b))
    stations = [(a, A[:2]), (b, B[:2])]
    for name in others:
        start = planner.nearest_reachable(
            kitchen.stations[name].stand[:2], kitchen.stations[name].stand[:2]
        )[0]
        dist = planner.distances_from(start)
        to = [dist[planner.grid.cell(planner.nearest_reachable(start, p[:2])[0])] for p in (A, B)]
        near = int(np.argmin(to))
        if abs(to[0] - to[1]) > 0.5:
            break
    # The far station is the heavier mode; a light mode sits right at the start.
    far, close = (A, B)[1 - near], (A, B)[near]
    start3 = [*start, 1.6]
    model = FakeRobotModel(
        {"the task": [(0.5, far, 0.05), (0.35, close, 0.05), (0.15, start3, 0.05)]}, k=3
    )
    table_mean = (A + B) / 2  # the moment-matched region lies between the stations
    kwargs = dict(task="the task", task_index=0, true_sigma=0.6, start_xy=start, start_yaw=0.0)
    e = navigation.run_episode(
        model, kitchen, planner, true_mean=table_mean, image_size=8, render=model.render,
        true_modes=stations, **kwargs,
    )  # fmt: skip
    assert e.goal_mode == 0 and np.linalg.norm(e.pred_mean - far[:2]) < 1e-5
    assert e.success and e.final_distance <= navigation.SUCCESS_RADIUS
    # The rule before goes to the nearer heavy mode, at the other station: a success too.
    near_goal = modes.choose_goal(planner, start, [far[:2], close[:2], start], [0.5, 0.35, 0.15],
                                  rule="nearest")  # fmt: skip
    assert near_goal[0] == 1
    assert e.shortest == pytest.approx(
        min(planner.shortest_to_disc(start, c, navigation.SUCCESS_RADIUS) for _, c in stations)
    )
    row = e.summary()
    assert row["true_stations"] == [a, b] and len(row["pred_modes"]) == 3
    assert [m["weight"] for m in row["pred_modes"]] == [0.5, 0.35, 0.15]
    assert row["pred_error"] < 1e-4  # to the nearest true station, not to the table's mean
    # Against the table's single region (between the stations) the same path is a miss: the
    # multi-station truth is what made it a success.
    single = navigation.run_episode(
        model, kitchen, planner, true_mean=table_mean, image_size=8, render=model.render,
        **{**kwargs, "true_sigma": 0.05},
    )  # fmt: skip
    assert not single.success and "true_modes" not in single.summary()
    # The unimodal robot (K = 1) goes to its one region, the moment-matched one between the
    # stations, where nobody stood: a miss.
    uni = FakeRobotModel({"the task": [(1.0, table_mean, 0.6)]}, k=1)
    e1 = navigation.run_episode(
        uni, kitchen, planner, true_mean=table_mean, image_size=8, render=uni.render,
        true_modes=stations, **kwargs,
    )  # fmt: skip
    assert "pred_modes" not in e1.summary() and e1.goal_mode is None
    assert np.linalg.norm(e1.pred_mean - table_mean[:2]) < 1e-5
    assert e1.true_stations == (a, b) and not e1.success


def rows_without_modes(episodes):
    return [{k: v for k, v in e.summary().items() if k not in ("pred_modes", "goal_mode")}
            for e in episodes]  # fmt: skip


def test_k1_episodes_equal_the_unimodal_code_path(kitchen):
    """A K = 1 model and a K = 2 model whose second mode has weight 0 navigate identically."""
    names = sorted(kitchen.stations)
    tasks = [
        {"index": i, "kitchen": kitchen.key, "description": f"use the {n}",
         "mean": [*kitchen.stations[n].stand[:2], 1.6], "sigma": 0.05}
        for i, n in enumerate(names)
    ]  # fmt: skip
    off = np.array([0.4, -0.3, 0.0])
    one = {t["description"]: [(1.0, np.add(t["mean"], off), 0.2)] for t in tasks}
    two = {k: v + [(0.0, [0.5, 0.5, 1.6], 0.1)] for k, v in one.items()}
    runs = []
    for model in (FakeRobotModel(one, 1), FakeRobotModel(two, 2)):
        runs.append(
            navigation.run_episodes(
                model, {kitchen.key: kitchen}, {kitchen.key: 1.6}, tasks, episodes=5, seed=3,
                image_size=8, render=model.render, progress=False,
            )
        )  # fmt: skip
    assert rows_without_modes(runs[0]) == rows_without_modes(runs[1])
    assert all("pred_modes" not in e.summary() for e in runs[0])
    assert all(e.summary()["goal_mode"] == 0 for e in runs[1])
    # And true_modes={} (no multi-station task) is the unimodal path too.
    uni = FakeRobotModel(one, 1)
    again = navigation.run_episodes(
        uni, {kitchen.key: kitchen}, {kitchen.key: 1.6}, tasks, episodes=5,
        seed=3, image_size=8, render=uni.render, progress=False,
        true_modes={},
    )  # fmt: skip
    assert [e.summary() for e in again] == [e.summary() for e in runs[0]]


def test_multi_station_starts_keep_away_from_every_station(kitchen):
    planner, a, b, _ = two_stations(kitchen)
    stations = [(n, np.asarray(kitchen.stations[n].stand[:2], np.float64)) for n in (a, b)]
    task = {"index": 7, "kitchen": kitchen.key, "description": "t", "mean": [0, 0, 1.6],
            "sigma": 0.5}  # fmt: skip
    model = FakeRobotModel({"t": [(0.6, [*stations[0][1], 1.6], 0.05),
                                  (0.4, [*stations[1][1], 1.6], 0.05)]}, 2)  # fmt: skip
    for mode in navigation.START_MODES:
        eps = navigation.run_episodes(
            model, {kitchen.key: kitchen}, {kitchen.key: 1.6}, [task], episodes=4, seed=0,
            image_size=8, render=model.render, progress=False, start_mode=mode,
            true_modes={7: stations},
        )  # fmt: skip
        for e in eps:
            assert e.true_stations == (a, b)
            assert all(
                np.linalg.norm(e.start - c) >= navigation.MIN_START_DISTANCE for _, c in stations
            )
            assert e.success  # perfect modes: the nearer heavy one is a true station


def test_obstacle_bounds_every_mode_and_leaves_out_light_ones():
    rng = np.random.default_rng(0)
    mu = np.array([[[1.0, 1.0, 1.6], [3.0, -1.0, 1.6], [9.0, 9.0, 1.6]],
                   [[0.5, -1.5, 1.6], [0.5, -1.5, 1.6], [0.5, -1.5, 1.6]]])  # fmt: skip
    sigma = np.array([[0.2, 0.3, 0.2], [0.1, 0.1, 0.1]])
    w = np.array([[0.6, 0.37, 0.03], [0.5, 0.3, 0.2]])
    obs = obstacles.task_obstacle(mu, sigma, weights=w)
    assert obs.tasks.tolist() == [0, 0, 1, 1, 1] and obs.weights.tolist() == [
        0.6,
        0.37,
        0.5,
        0.3,
        0.2,
    ]
    for t, k in ((0, 0), (0, 1), (1, 0)):
        a = rng.uniform(0, 2 * np.pi, 300)
        r = obstacles.SIGMA_BOUND * sigma[t, k]
        ring = mu[t, k, :2] + r * np.stack([np.cos(a), np.sin(a)], -1)
        assert obs.contains(ring).all() and obs.contains(ring, hull=False).all()
    # The 0.03 mode far away is no part of it; at the threshold it would be.
    assert not obs.contains([[9.0, 9.0]])[0]
    w2 = w.copy()
    w2[0] = [0.55, 0.4, obstacles.MODE_MIN_WEIGHT]
    assert obstacles.task_obstacle(mu, sigma, weights=w2).contains([[9.0, 9.0]])[0]
    # Each task keeps its heaviest mode even when all its weights are under the threshold.
    kept = obstacles.flatten_modes(mu[:1], sigma[:1], [[0.01, 0.04, 0.02]])
    assert kept[2].tolist() == [0] and np.allclose(kept[0], mu[0, 1])
    with pytest.raises(ValueError, match="needs weights"):
        obstacles.task_obstacle(mu, sigma)
    with pytest.raises(ValueError, match=r"weights must be \[T, K\]"):
        obstacles.task_obstacle(mu, sigma, weights=w[:, :2])


def test_k1_obstacle_equals_the_unimodal_one():
    mu = np.array([[1.0, 0.5, 1.6], [2.5, -1.0, 1.5], [0.4, -0.7, 1.6]])
    sigma = np.array([0.2, 0.35, 0.1])
    base = obstacles.task_obstacle(mu, sigma, origin=[3.0, 2.0, 1.6], yaw=0.7)
    one = obstacles.task_obstacle(
        mu[:, None], sigma[:, None], origin=[3.0, 2.0, 1.6], yaw=0.7, weights=np.ones((3, 1))
    )
    # A second mode under the threshold changes nothing either.
    mu2 = np.concatenate([mu[:, None], mu[:, None] + 5.0], 1)
    two = obstacles.task_obstacle(
        mu2, np.stack([sigma, sigma], 1), origin=[3.0, 2.0, 1.6], yaw=0.7,
        weights=np.array([[0.99, 0.01]] * 3),
    )  # fmt: skip
    for other in (one, two):
        for field in ("hull", "centres", "radii", "points", "hull_world"):
            assert np.array_equal(getattr(base, field), getattr(other, field)), field
        assert other.tasks.tolist() == [0, 1, 2]


class FakeObstacleModel:
    def __init__(self, k):
        self.modes = k

    def predict(self, images, texts):
        assert self.modes == 1
        return np.array([[[1.0, 1.0, 1.6]] * len(texts)]), np.array([[0.2] * len(texts)])

    def predict_modes(self, images, texts):
        w = np.array([[[0.7, 0.3]] * len(texts)])
        mu = np.array([[[[1.0, 1.0, 1.6], [3.0, -2.0, 1.6]]] * len(texts)])
        return w, mu, np.full((1, len(texts), 2), 0.2)


def test_from_image_bounds_a_mixture_runs_modes():
    image = np.zeros((8, 8, 3), np.uint8)
    mixture = obstacles.from_image(FakeObstacleModel(2), image, ["a"], origin=[0, 0, 1.6], yaw=0)
    assert mixture.contains([[1.0, 1.0], [3.0, -2.0]]).all() and len(mixture.centres) == 2
    unimodal = obstacles.from_image(FakeObstacleModel(1), image, ["a"])
    assert not unimodal.contains([[3.0, -2.0]])[0] and len(unimodal.centres) == 1


def fake_truth(kitchen):
    stands = {n: list(s.stand[:2]) for n, s in kitchen.stations.items()}
    a, b = sorted(stands)[:2]
    take = {
        "segments": [
            {"start": 1.0, "end": 4.0, "step_unique_id": 11, "station": a},
            {"start": 6.0, "end": 9.0, "step_unique_id": 11, "station": b},
            {"start": 10.0, "end": 12.0, "step_unique_id": 12, "station": a},
        ],
        "stands": [
            {"start": 0.5, "end": 4.5, "station": a, "spot": [1.0, 1.0]},
            {"start": 5.5, "end": 9.5, "station": b, "spot": [2.0, 3.0]},
            {"start": 9.8, "end": 12.5, "station": a, "spot": [1.2, 1.0]},
        ],
        "modes": {"11": [a, b], "12": [a]},
    }
    return {"kitchens": {kitchen.key: {"takes": {"take0": take}}}}, a, b


def test_true_stations_from_the_ground_truth(kitchen):
    raw, a, b = fake_truth(kitchen)
    kitchens = {kitchen.key: kitchen}
    row = {"kitchen": kitchen.key, "take_name": "take0", "task_id": "11"}
    got = modes.true_stations(raw, kitchens, row)
    assert [n for n, _ in got] == [a, b]
    # Where the person stood for that step (not the station's other visits).
    assert np.allclose(got[0][1], [1.0, 1.0]) and np.allclose(got[1][1], [2.0, 3.0])
    assert [n for n, _ in modes.true_stations(raw, kitchens, {**row, "task_id": 12})] == [a]
    # No `modes` (an older world): the stations of the take's segments of that step.
    del raw["kitchens"][kitchen.key]["takes"]["take0"]["modes"]
    assert [n for n, _ in modes.true_stations(raw, kitchens, row)] == [a, b]
    # No stands recorded: the stations' standing spots.
    del raw["kitchens"][kitchen.key]["takes"]["take0"]["stands"]
    got = modes.true_stations(raw, kitchens, row)
    assert np.allclose(got[1][1], kitchen.stations[b].stand[:2])
    assert modes.true_stations(raw, kitchens, {**row, "take_name": "other"}) == []
    raw["kitchens"][kitchen.key]["takes"]["take0"]["modes"] = {"11": [a, "dish_rack_2"]}
    with pytest.raises(navigation.NavigationError, match="dish_rack_2"):
        modes.true_stations(raw, kitchens, row)


class E:
    """An episode stand-in for `compare`: success, SPL, multi-station or not."""

    def __init__(self, success, multi):
        self.success = success
        self.true_modes = np.zeros((2, 2)) if multi else None

    def summary(self):
        return {"spl": 0.5 if self.success else 0.0}


def test_compare_counts_pairs_on_each_kind_of_task(tmp_path):
    uni = [E(s, m) for s, m in [(0, 1), (0, 1), (1, 1), (0, 1), (1, 0), (1, 0), (0, 0)]]
    mix = [E(s, m) for s, m in [(1, 1), (1, 1), (1, 1), (0, 1), (1, 0), (0, 0), (0, 0)]]
    info = {"unimodal": {"workdir": "u", "modes": 1}, "mixture": {"workdir": "m", "modes": 3}}
    got = modes.compare(uni, mix, info)
    multi, single = got["multi_station"], got["single_station"]
    assert multi["unimodal"] == {"n": 4, "success": 0.25, "spl": 0.125}
    assert multi["mixture"]["success"] == 0.75
    assert multi["paired"] == {"both": 1, "unimodal_only": 0, "mixture_only": 2, "neither": 1,
                               "mcnemar_p": 0.5}  # fmt: skip
    assert single["unimodal"]["n"] == 3 and single["paired"]["unimodal_only"] == 1
    alone = modes.compare(uni, None, {"unimodal": info["unimodal"]})
    assert "mixture" not in alone["multi_station"] and "paired" not in alone["multi_station"]
    # The report: a `modes` entry and a table in navigation.md.
    setup = dict(command="c", workdir="w", step=1, seed=0, start="station", kitchens=["k"],
                 robot_radius=0.25, camera_pitch=0.35, image_size=8)  # fmt: skip
    summary = {k: 0.0 for k in ("success_rate", "spl", "success_rate_0.5m", "goal_in_region_rate")}
    summary.update(episodes=7, path_ratio_mean=None, path_ratio_median=None, collisions=0)
    summary.update(final_distance_median=None, pred_error_median=None, min_clearance=None)
    mixture = {"workdir": "m", "step": 2, "modes": 3, "summary": summary, "episodes": []}
    navigation.write_report(str(tmp_path), summary, [], setup, [], modes=got, mixture=mixture)
    report = json.loads((tmp_path / "navigation.json").read_text())
    assert list(report) == ["setup", "summary", "modes", "mixture", "episodes"]
    assert report["modes"]["multi_station"]["paired"]["mixture_only"] == 2
    md = (tmp_path / "navigation.md").read_text()
    assert "| multi-station | 4 | 0.250, 0.125 | 0.750, 0.375 | 1 / 0 / 2 / 1 | 0.5 |" in md


def test_episode_figure_draws_every_mode(kitchen, tmp_path):
    planner, a, b, others = two_stations(kitchen)
    A, B = (stand3(kitchen, n) for n in (a, b))
    start = planner.nearest_reachable(
        kitchen.stations[others[0]].stand[:2], kitchen.stations[others[0]].stand[:2]
    )[0]
    model = FakeRobotModel({"t": [(0.62, A, 0.1), (0.38, B, 0.15)]}, 2)
    e = navigation.run_episode(
        model, kitchen, planner, task="t", task_index=0, true_mean=(A + B) / 2, true_sigma=1.0,
        start_xy=start, start_yaw=0.0, image_size=8, render=model.render, keep_image=True,
        true_modes=[(a, A[:2]), (b, B[:2])],
    )  # fmt: skip
    path = tmp_path / "episode.png"
    navigation.plot_episode(e, kitchen, planner.grid, str(path))
    assert path.stat().st_size > 0
    import matplotlib.pyplot as plt

    texts = []
    orig = plt.Axes.annotate

    def spy(self, text, *args, **kw):
        texts.append(text)
        return orig(self, text, *args, **kw)

    plt.Axes.annotate = spy
    try:
        navigation.plot_episode(e, kitchen, planner.grid, str(tmp_path / "again.png"))
    finally:
        plt.Axes.annotate = orig
    assert "w=0.62" in texts and "w=0.38" in texts and a in texts and b in texts


def test_cli_describes_the_mixture_flag(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert "--mixture-workdir" in out and "multi-station" in out


def test_an_unknown_task_set_is_named(tmp_path):
    from slapjax import navigation

    with pytest.raises(navigation.NavigationError, match="--tasks must be one of unseen"):
        navigation.navigate(str(tmp_path), tasks="seen_only")
