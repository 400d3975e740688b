"""Navigation: exact clearance, paths that keep out of inflated obstacles, clear failures, episodes,
figures and the report."""

import json

import navigation_checks
import numpy as np
import pytest
import shapely
from navigation_checks import check_table

from slapjax import geometry, navigation, obstacles
from slapjax.navigation import cli

RES = 0.1


def wall_grid(gap: bool, radius=0.25):
    """A 4 m x 3 m room split by a wall at x = 2 m, with a 1 m doorway when `gap`."""
    occ = np.zeros((30, 40), bool)
    occ[:, 19:21] = True
    if gap:
        occ[12:22, 19:21] = False
    return navigation.grid_from_occupancy(occ, RES, radius)


def test_clearance_is_exact_distance_to_boxes_and_walls():
    grid = navigation.grid_from_boxes(
        (3.0, 2.0), [[1.0, 0.5, 1.5, 1.0]], resolution=0.25, radius=0.2
    )
    c = grid.centres()
    box = shapely.box(1.0, 0.5, 1.5, 1.0)
    for j in range(grid.shape[0]):
        for i in range(grid.shape[1]):
            x, y = c[j, i]
            want = min(shapely.Point(x, y).distance(box), x, 3.0 - x, y, 2.0 - y)
            assert grid.clearance[j, i] == pytest.approx(want, abs=1e-12)
    assert grid.occupied[grid.cell((1.2, 0.7))]


def test_paths_never_cross_an_inflated_obstacle():
    grid = wall_grid(gap=True)
    planner = navigation.Planner(grid)
    rng = np.random.default_rng(0)
    free = np.argwhere(grid.passable)
    planned = 0
    for _ in range(25):
        a, b = (grid.centre(tuple(free[k])) for k in rng.integers(len(free), size=2))
        result = planner.plan(a, b)
        assert result.reachable, result.reason
        cells = np.floor(result.path / RES).astype(int)
        assert grid.passable[cells[:, 1], cells[:, 0]].all()
        # Exact: the whole polyline, not just its vertices, keeps the robot radius clear.
        assert navigation.path_clearance(result.path, grid) >= grid.radius
        assert not navigation.collides(result.path, grid)
        assert result.length == pytest.approx(
            np.sum(np.linalg.norm(np.diff(result.path, axis=0), axis=1))
        )
        planned += 1
    # Crossing the wall means going through the doorway.
    result = planner.plan((0.5, 0.5), (3.5, 0.5))
    crossing = result.path[np.argmin(np.abs(result.path[:, 0] - 2.0))]
    assert 1.2 + grid.radius <= crossing[1] <= 2.2 - grid.radius
    assert planned == 25


def test_collision_check_catches_a_path_through_a_wall():
    grid = wall_grid(gap=False)
    assert navigation.collides(np.array([[0.5, 1.5], [3.5, 1.5]]), grid)
    assert navigation.path_clearance(np.array([[0.5, 1.5], [3.5, 1.5]]), grid) == 0.0


def test_unreachable_goals_give_a_reason_not_a_crash():
    planner = navigation.Planner(wall_grid(gap=False))
    result = planner.plan((0.5, 1.5), (3.5, 1.5))
    assert not result.reachable and result.path is None
    assert "not connected" in result.reason
    result = planner.plan((0.5, 1.5), (2.0, 1.5))
    assert not result.reachable and "from an obstacle" in result.reason
    result = planner.plan((0.05, 0.05), (0.5, 1.5))
    assert not result.reachable and result.reason.startswith("start")
    assert planner.nearest_reachable((0.05, 0.05), (0.5, 1.5)) is None
    assert planner.shortest_to_disc((0.5, 1.5), (3.5, 1.5), 0.3) == np.inf


def test_a_task_obstacle_is_a_region_to_avoid():
    grid = navigation.grid_from_boxes((6.0, 6.0), [], resolution=RES)
    obs = obstacles.task_obstacle([[2.0, 1.5], [2.0, 3.5]], [0.25, 0.25], sigma_bound=2.0)
    direct = navigation.Planner(grid).plan((0.5, 2.5), (5.5, 2.5))
    assert shapely.LineString(direct.path).intersects(obs.polygon)
    avoid = navigation.Planner(grid.avoiding(obs.polygon))
    around = avoid.plan((0.5, 2.5), (5.5, 2.5))
    assert around.reachable and around.length > direct.length
    assert shapely.LineString(around.path).distance(obs.polygon) >= grid.radius
    inside = avoid.plan((2.0, 2.5), (5.5, 2.5))
    assert not inside.reachable and "region to avoid" in inside.reason


def test_nearest_keysteps_for_the_papers_task_set():
    keysteps = {
        "1": {"kind": "stove", "description": "Boil water in a pot on the stove"},
        "2": {"kind": "stove", "description": "Heat oil in the skillet on the stove"},
        "3": {"kind": "sink", "description": "Rinse the lettuce leaves in the sink"},
        "4": {"kind": "sink", "description": "Wash the tomatoes in the sink"},
        "5": {"kind": "counter", "description": "Wash nothing at the counter"},
    }
    tasks = [
        {"index": i, "task_id": k, "kitchen": "k", **v} for i, (k, v) in enumerate(keysteps.items())
    ]
    got = navigation.nearest_keystep_tasks(navigation.TASK_SET, tasks, keysteps)
    assert [t["description"] for t in got] == [
        "Heat oil in the skillet on the stove",
        "Wash the tomatoes in the sink",
    ]
    # The demo kitchen: the first one listed with a task of every kind of the task set.
    sinkless = [{**t, "kitchen": "a"} for t in tasks if t["kind"] != "sink"]
    key, nearest = navigation.demo_tasks(["a", "k"], sinkless + tasks, keysteps)
    assert key == "k" and [t["index"] for t in nearest] == [t["index"] for t in got]
    assert navigation.demo_tasks(["a"], sinkless, keysteps) is None


class OracleModel:
    """A fake predictor: the true region in the view's frame (camera pose from render)."""

    def __init__(self, region_of):
        self.region_of = region_of
        self.T = None

    def render(self, kitchen, T, size):
        # The renderer compiles per view (its culled box count): too slow for a unit test.
        self.T = T
        return np.full((size, size, 3), 128, np.uint8)

    def predict(self, images, texts):
        assert images.dtype == np.uint8 and images.shape[0] == 1
        origin, yaw = geometry.ego_frame(self.T)
        mu = [geometry.world_to_ego(np.asarray(self.region_of[t][0]), origin, yaw) for t in texts]
        return np.asarray(mu, np.float32)[None], np.asarray(
            [[self.region_of[t][1] for t in texts]], np.float32
        )


@pytest.fixture(scope="module")
def kitchen():
    from slapjax.sim import world

    return world.make_kitchen(0, np.random.default_rng(0))


def test_episode_loop_with_an_oracle_predictor(kitchen, tmp_path):
    names = sorted(kitchen.stations)
    tasks = [
        {
            "index": i,
            "kitchen": kitchen.key,
            "description": f"use the {name}",
            "mean": [*kitchen.stations[name].stand, 1.6],
            "sigma": 0.05,
        }
        for i, name in enumerate(names)
    ]
    model = OracleModel({t["description"]: (t["mean"], t["sigma"]) for t in tasks})
    for start_mode in navigation.START_MODES:
        episodes = check_oracle_episodes(model, kitchen, tasks, start_mode)
    # A figure of the last batch's first episode and the report around it.
    figure = str(tmp_path / "episode_00.png")
    navigation.plot_episode(episodes[0], kitchen, navigation.grid_from_kitchen(kitchen), figure)
    summary = navigation.summarize(episodes)
    setup = dict(command="test", workdir="w", step=1, seed=0, start="free", kitchens=[kitchen.key])
    setup.update(robot_radius=0.25, camera_pitch=0.35, image_size=8)
    rows = [e.summary() for e in episodes]
    navigation.write_report(str(tmp_path), summary, rows, setup, [figure])
    report = json.loads((tmp_path / "navigation.json").read_text())
    assert list(report) == ["setup", "summary", "episodes"] and report["episodes"] == rows
    assert "![episode_00.png](episode_00.png)" in (tmp_path / "navigation.md").read_text()
    assert (tmp_path / "episode_00.png").stat().st_size > 0


def check_oracle_episodes(model, kitchen, tasks, start_mode):
    episodes = navigation_checks.kitchen_episodes(
        model,
        kitchen,
        tasks,
        episodes=6,
        seed=0,
        keep_images=1,
        start_mode=start_mode,
    )
    if start_mode == "station":
        # Starts stand on some station's spot (within jitter and snapping), facing it.
        spots = np.array([st.stand[:2] for st in kitchen.stations.values()])
        for e in episodes:
            assert np.min(np.linalg.norm(spots - e.start, axis=1)) < 0.4
    summary = navigation.summarize(episodes)
    # Perfect regions: every episode ends at the task, along a path no longer than ~the shortest.
    assert summary["episodes"] == 6 and summary["collisions"] == 0
    assert summary["success_rate"] == 1.0, [e.summary() for e in episodes]
    # SPL stays under 1 even so: the goal is the region's mean, the shortest path stops at its disc.
    assert summary["spl"] > 0.6
    for e in episodes:
        assert e.plan.length <= e.shortest + navigation.success_radius(e.true_sigma) + 0.2
    assert summary["min_clearance"] >= navigation.ROBOT_RADIUS
    assert episodes[0].image.shape == (8, 8, 3)
    for e in episodes:
        assert np.linalg.norm(e.start - e.true_mean) >= navigation.MIN_START_DISTANCE
    return episodes


def test_navigate_names_a_missing_run(tmp_path, capsys):
    assert cli.main(["--workdir", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "not a training run" in capsys.readouterr().err


class ViewOracle:
    """A fake predictor for several views at once: the true region seen from each view's pose
    (render records the poses in order), with a sigma of its own per view, as a K = 1 run."""

    def __init__(self, region_of, sigmas=(0.05,)):
        self.region_of = region_of
        self.sigmas = sigmas
        self.poses = []

    def render(self, kitchen, T, size):
        self.poses.append(np.asarray(T))
        return np.full((size, size, 3), 128, np.uint8)

    def predict(self, images, texts):
        poses = self.poses[-len(images) :]
        mu, sigma = [], []
        for i, T in enumerate(poses):
            origin, yaw = geometry.ego_frame(T)
            mu.append(
                [geometry.world_to_ego(np.asarray(self.region_of[t]), origin, yaw) for t in texts]
            )
            sigma.append([self.sigmas[i % len(self.sigmas)]] * len(texts))
        return np.asarray(mu, np.float32), np.asarray(sigma, np.float32)


def station_tasks(kitchen):
    return [
        {
            "index": i,
            "kitchen": kitchen.key,
            "description": f"use the {name}",
            "mean": [*kitchen.stations[name].stand, 1.6],
            "sigma": 0.05,
        }
        for i, name in enumerate(sorted(kitchen.stations))
    ]


def oracle_episodes(model, kitchen, tasks, look_around, seed=0, start_mode="free"):
    return navigation_checks.kitchen_episodes(
        model,
        kitchen,
        tasks,
        episodes=5,
        seed=seed,
        start_mode=start_mode,
        look_around=look_around,
    )


def test_looking_around_turns_on_the_spot_and_fuses_the_views(kitchen):
    tasks = station_tasks(kitchen)
    model = ViewOracle({t["description"]: t["mean"] for t in tasks}, sigmas=(0.05, 0.1, 0.2, 0.4))
    one = oracle_episodes(model, kitchen, tasks, 1)
    model.poses.clear()
    four = oracle_episodes(model, kitchen, tasks, 4)
    # Four views per episode from the start, a quarter turn apart, the first the start's own.
    assert len(model.poses) == 4 * len(four)
    for i, e in enumerate(four):
        poses = np.stack(model.poses[4 * i : 4 * i + 4])
        origin, yaw = geometry.ego_frame(poses)
        np.testing.assert_allclose(origin[:, :2], np.repeat(e.start[None], 4, 0), atol=1e-12)
        assert yaw[0] == pytest.approx(geometry.wrap_angle(e.start_yaw), abs=1e-9)
        np.testing.assert_allclose(geometry.wrap_angle(np.diff(yaw)), np.pi / 2, atol=1e-9)
    # The same seed: the same episodes whatever the number of views.
    for a, b in zip(one, four, strict=True):
        assert (a.task_index, a.start_yaw) == (b.task_index, b.start_yaw)
        np.testing.assert_array_equal(a.start, b.start)
    # Every view saw the truth, so the fusion is the truth with the product's sigma.
    want = 1 / np.sqrt(sum(s**-2 for s in (0.05, 0.1, 0.2, 0.4)))
    for e in four:
        np.testing.assert_allclose(e.pred_mean, e.true_mean, atol=1e-5)
        assert e.pred_sigma == pytest.approx(want, rel=1e-5)
        assert e.success and e.summary()["look_around"] == 4
    assert "look_around" not in one[0].summary()  # one view: today's rows


class SightOracle(ViewOracle):
    """Sees the truth only where the task's place is in view (within 45 degrees of the
    heading); from the other views it answers, sure of itself, a place 1.5 m behind it."""

    def predict(self, images, texts):
        mu, sigma = super().predict(images, texts)
        ahead = np.abs(np.arctan2(mu[..., 1], mu[..., 0])) <= np.pi / 4
        mu = np.where(ahead[..., None], mu, np.array([-1.5, 0.0, 0.0], np.float32))
        return mu, np.where(ahead, 0.5, 0.01).astype(np.float32)


def test_the_fusion_rule_reaches_the_episodes(kitchen):
    """With --fusion in_view only the views that see the task enter: every episode reaches
    it; the product, which trusts the confident views facing away, mostly does not."""
    tasks = station_tasks(kitchen)
    model = SightOracle({t["description"]: t["mean"] for t in tasks})

    def episodes(rule):
        return navigation_checks.kitchen_episodes(
            model,
            kitchen,
            tasks,
            episodes=5,
            seed=0,
            start_mode="free",
            look_around=4,
            fusion_rule=rule,
        )

    gated = episodes("in_view")
    product = episodes("product")
    for e in gated:
        np.testing.assert_allclose(e.pred_mean, e.true_mean[:2], atol=1e-4)
        assert e.success and e.summary()["fusion"] == "in_view"
    assert sum(e.success for e in product) < len(product)
    assert "fusion" not in product[0].summary()
    # "familiar" keeps the views of the highest score, here 1 where the view sees the task.
    with pytest.raises(navigation.NavigationError, match="needs a familiarity score"):
        episodes("familiar")
    one = tasks[:1]

    def familiarity(images):
        ego = [
            geometry.world_to_ego(np.asarray(one[0]["mean"]), *geometry.ego_frame(T))
            for T in model.poses[-len(images) :]
        ]
        return np.array([abs(np.arctan2(p[1], p[0])) <= np.pi / 4 for p in ego], float)

    familiar = navigation_checks.kitchen_episodes(
        model,
        kitchen,
        one,
        episodes=3,
        seed=0,
        start_mode="free",
        look_around=4,
        fusion_rule="familiar",
        familiarity=familiarity,
    )
    for e in familiar:
        np.testing.assert_allclose(e.pred_mean, e.true_mean[:2], atol=1e-4)
        assert e.summary()["fusion"] == "familiar"


def test_a_bad_fusion_rule_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--workdir", str(tmp_path), "--fusion", "best"])
    assert "invalid choice: 'best'" in capsys.readouterr().err


def test_the_same_seed_gives_the_same_episodes(kitchen):
    tasks = station_tasks(kitchen)
    model = ViewOracle({t["description"]: t["mean"] for t in tasks})
    for start_mode in navigation.START_MODES:
        a = [e.summary() for e in oracle_episodes(model, kitchen, tasks, 2, 3, start_mode)]
        b = [e.summary() for e in oracle_episodes(model, kitchen, tasks, 2, 3, start_mode)]
        c = [e.summary() for e in oracle_episodes(model, kitchen, tasks, 2, 4, start_mode)]
        assert a == b
        assert [r["start"] for r in a] != [r["start"] for r in c]


def test_a_bad_look_around_is_named(tmp_path, capsys):
    assert cli.main(["--workdir", str(tmp_path), "--look-around", "1,4"]) == 2
    assert "a list needs --table" in capsys.readouterr().err
    assert cli.main(["--workdir", str(tmp_path), "--look-around", "0"]) == 2
    assert "views must be >= 1" in capsys.readouterr().err
    assert cli.main(["--workdir", str(tmp_path), "--look-around", "four"]) == 2
    assert "--look-around 'four'" in capsys.readouterr().err
    assert cli.main(["--workdir", str(tmp_path), "--table", "--mixture-workdir", "x"]) == 2
    assert "--table navigates one run" in capsys.readouterr().err
    assert cli.main(["--workdir", str(tmp_path), "--table", "--tasks", "seen"]) == 2
    assert "--table navigates its own tasks and starts" in capsys.readouterr().err


def test_the_table_has_four_cells_per_number_of_views(kitchen, tmp_path):
    tasks = station_tasks(kitchen)
    model = ViewOracle({t["description"]: t["mean"] for t in tasks})
    cells = {}
    for n in (1, 4):
        cells[n] = {}
        for kind in navigation.TABLE_TASKS:
            for start in navigation.START_MODES:
                eps = oracle_episodes(model, kitchen, tasks, n, start_mode=start)
                name = navigation.cell_name(kind, start)
                cells[n][name] = (eps, navigation.summarize(eps), f"look_around_{n}/{name}")
    setup = dict(command="test", workdir="w", step=1, seed=0, episodes=5, kitchens=[kitchen.key])
    setup.update(robot_radius=0.25, camera_pitch=0.35, image_size=8)
    report = navigation.write_table(str(tmp_path), setup, cells)
    assert json.loads((tmp_path / "navigation.json").read_text()) == report
    check_table(report, [1, 4], 5)
    paired = report["tables"]["4"]["seen_free"]["paired_with_one_view"]
    assert paired["both"] == 5 and paired["mcnemar_p"] == 1.0  # the oracle always succeeds
    md = (tmp_path / "navigation.md").read_text()
    assert "| seen | free | 5 | [100%, " in md
    assert "(look_around_4/unseen_station/navigation.md)" in md

    # A table stopped half way shows the cells done so far.
    partial = {1: cells[1], 4: {"seen_station": cells[4]["seen_station"]}}
    navigation.write_table(str(tmp_path / "partial"), {**setup, "complete": False}, partial)
    md = (tmp_path / "partial" / "navigation.md").read_text()
    assert "| seen | free | 5 | [100%, " in md and "not yet" in md and "Partial" in md

    # The evaluation report links it, with the table, from the run folder.
    from types import SimpleNamespace

    from slapjax.evaluators import navigation as section

    run = tmp_path / "run"
    assert section.compute(SimpleNamespace(workdir=str(run)), {}) == {"navigation": None}
    assert "`make navigate EXP=<experiment>`" in "\n".join(section.markdown({}))
    (run / "navigation").mkdir(parents=True)
    (run / "navigation" / "navigation.json").write_text(json.dumps(report))
    entry = section.compute(SimpleNamespace(workdir=str(run)), {})
    lines = "\n".join(section.markdown(entry))
    assert "[navigation/navigation.md](navigation/navigation.md)" in lines
    assert "(navigation/look_around_4/unseen_station/navigation.md)" in lines
    assert "| seen | free | 5 | [100%, " in lines
