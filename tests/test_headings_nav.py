"""Navigation with headings: the robot ends turned to its predicted heading (navigation.facing)."""

import json

import navigation_checks
import numpy as np
import pytest

from slapjax import geometry, headings, navigation
from slapjax.navigation import facing, report


class HeadingOracle:
    """A fake run with a heading: from each view (render records the poses) the true region and
    the true world heading plus `offset`, both in the view's egocentric frame (K = 1)."""

    heading = True

    def __init__(self, truth, offset=0.0, kappa=40.0):
        self.truth = truth  # description -> (mean [3], world heading)
        self.offset, self.kappa = offset, kappa
        self.poses = []

    def render(self, kitchen, T, size):
        self.poses.append(np.asarray(T))
        return np.full((size, size, 3), 128, np.uint8)

    def _frames(self, n):
        return [geometry.ego_frame(T) for T in self.poses[-n:]]

    def predict(self, images, texts):
        mu = [
            [geometry.world_to_ego(np.asarray(self.truth[t][0]), o, y) for t in texts]
            for o, y in self._frames(len(images))
        ]
        return np.asarray(mu, np.float32), np.full((len(images), len(texts)), 0.05, np.float32)

    def predict_heading(self, images, texts):
        mean = [
            [headings.to_ego(self.truth[t][1] + self.offset, y) for t in texts]
            for _, y in self._frames(len(images))
        ]
        return np.asarray(mean, np.float32), np.full(
            (len(images), len(texts)), self.kappa, np.float32
        )


class NoHeading(HeadingOracle):
    heading = False

    def predict_heading(self, images, texts):
        raise AssertionError("a run without a heading is never asked for one")


@pytest.fixture(scope="module")
def kitchen():
    from slapjax.sim import world

    return world.make_kitchen(0, np.random.default_rng(0))


def station_tasks(kitchen):
    """A task per station, done on its spot facing it (the task table's rows, with headings)."""
    out = []
    for i, name in enumerate(sorted(kitchen.stations)):
        st = kitchen.stations[name]
        mean = [*st.stand[:2], 1.6]
        heading = {"mean": st.facing_yaw(), "kappa": 50.0}
        mode = {"weight": 1.0, "mean": mean, "sigma": 0.05, "heading": heading}
        out.append(
            dict(index=i, kitchen=kitchen.key, description=f"use the {name}", mean=mean,
                 sigma=0.05, heading=heading, modes=[mode])
        )  # fmt: skip
    return out


def episodes(model, kitchen, tasks, look_around=1, start_mode="free"):
    return navigation_checks.kitchen_episodes(
        model,
        kitchen,
        tasks,
        episodes=6,
        seed=0,
        start_mode=start_mode,
        look_around=look_around,
    )


def truth_of(tasks):
    return {t["description"]: (t["mean"], t["heading"]["mean"]) for t in tasks}


@pytest.mark.parametrize("look_around", [1, 4])
def test_the_robot_ends_turned_to_the_predicted_heading(kitchen, look_around):
    tasks = station_tasks(kitchen)
    eps = episodes(HeadingOracle(truth_of(tasks)), kitchen, tasks, look_around)
    by_index = {t["index"]: t for t in tasks}
    for e in eps:
        row = e.summary()
        assert e.success
        want = by_index[e.task_index]["heading"]["mean"]
        # Every view answered the truth in its own frame: back in the world it is the truth.
        assert abs(headings.wrap(e.pred_heading[0] - want)) < 1e-5
        assert row["heading"]["success"] and row["heading"]["error_deg"] < 1e-3
        assert row["heading"]["true"] == pytest.approx(want, abs=1e-4)
        # Views that agree multiply: kappa adds up over the views.
        assert e.pred_heading[1] == pytest.approx(40.0 * look_around, rel=1e-5)
    s = navigation.summarize(eps)
    assert s["heading_success_rate"] == s["success_rate"] == 1.0
    assert s["heading_success_ratio"] == 1.0 and s["heading_error_median_deg"] < 1e-3
    # Arriving along its last step, a robot faces the station less often.
    assert s["path_heading_success_rate"] <= s["heading_success_rate"]


def test_a_heading_off_by_more_than_30_degrees_fails_only_the_heading(kitchen):
    tasks = station_tasks(kitchen)
    for offset, ok in ((np.radians(25.0), True), (np.radians(35.0), False), (np.pi, False)):
        eps = episodes(HeadingOracle(truth_of(tasks), offset=offset), kitchen, tasks)
        s = navigation.summarize(eps)
        assert s["success_rate"] == 1.0
        assert s["heading_success_rate"] == (1.0 if ok else 0.0), offset
        assert s["heading_error_median_deg"] == pytest.approx(np.degrees(offset), abs=1e-3)


def test_a_run_without_a_heading_reports_as_before(kitchen, tmp_path):
    tasks = station_tasks(kitchen)
    eps = episodes(NoHeading(truth_of(tasks)), kitchen, tasks)
    s = navigation.summarize(eps)
    assert not any(k.startswith(("heading", "path_heading")) for k in s)
    assert all("heading" not in e.summary() and e.pred_heading is None for e in eps)
    cell = report._cell(eps, s, None, "seen", "free", 1)
    assert not any("heading" in k for k in cell)


def test_reports_show_heading_success_beside_success(kitchen, tmp_path):
    tasks = station_tasks(kitchen)
    eps = episodes(HeadingOracle(truth_of(tasks), offset=np.radians(40.0)), kitchen, tasks)
    s = navigation.summarize(eps)
    setup = dict(command="test", workdir="w", step=1, seed=0, start="free", kitchens=[kitchen.key])
    setup.update(robot_radius=0.25, camera_pitch=0.35, image_size=8, episodes=6)
    navigation.write_report(str(tmp_path), s, [e.summary() for e in eps], setup, [])
    md = (tmp_path / "navigation.md").read_text()
    assert "## Facing the task" in md and "| predicted | 0.000 | 0% | 40.0 |" in md
    saved = json.loads((tmp_path / "navigation.json").read_text())
    assert saved["summary"]["heading_success_rate"] == 0.0
    table = report.write_table(str(tmp_path / "t"), setup, {1: {"seen_free": (eps, s, None)}})
    cell = table["tables"]["1"]["seen_free"]
    assert cell["heading_success"] == 0.0 and cell["success"] == 1.0
    assert "(facing 0%)" in (tmp_path / "t" / report.TABLE_MD).read_text()


def test_goal_heading_combines_the_views_that_saw_the_goal():
    # Two views, turned by theta from each other, see one heading: shifted by -theta in the
    # second's frame, one world heading; a third view put its mode 2 m away and does not vote.
    world, theta = 3.0, 1.2
    yaws = np.array([0.3, 0.3 + theta, -2.0])
    mean_ego = headings.to_ego(np.array([[world], [world], [0.0]]), yaws[:, None])
    assert headings.wrap(mean_ego[1, 0] - (mean_ego[0, 0] - theta)) == pytest.approx(0.0)
    kappa = np.array([[10.0], [30.0], [100.0]])
    means = np.array([[[1.0, 1.0]], [[1.1, 1.0]], [[3.0, 1.0]]])
    got, k = facing.goal_heading(mean_ego, kappa, yaws, means, np.array([1.05, 1.0]))
    assert headings.wrap(got - world) == pytest.approx(0.0, abs=1e-12) and k == pytest.approx(40)
    # No view near the goal: the nearest view's heading.
    got, k = facing.goal_heading(mean_ego, kappa, yaws, means, np.array([5.0, 1.0]))
    assert headings.wrap(got - 0.0) == pytest.approx(0.0, abs=1e-12) and k == 100.0


def test_true_heading_and_arrival_direction():
    task = {
        "heading": {"mean": 0.0, "kappa": 1.0},
        "modes": [
            {"mean": [0.0, 0.0, 1.6], "heading": {"mean": 1.0, "kappa": 9.0}},
            {"mean": [4.0, 0.0, 1.6], "heading": {"mean": -2.0, "kappa": 9.0}},
        ],
    }
    assert facing.true_heading(task, [3.5, 0.2]) == -2.0
    assert facing.true_heading(task, [0.5, 0.0]) == 1.0
    assert facing.true_heading({"mean": [0, 0, 0]}, [0, 0]) is None
    assert facing.arrival_yaw([[0, 0], [1, 0], [1, 1], [1, 1]], 2.0) == pytest.approx(np.pi / 2)
    assert facing.arrival_yaw([[0, 0]], 4.0) == pytest.approx(headings.wrap(4.0))


class MixtureHeadingOracle(HeadingOracle):
    """A K = 2 run: the true region (weight 0.9) and a light decoy 2 m off (weight 0.1, never a
    goal) that faces the other way; each mode's heading in the view's frame."""

    modes = 2

    def predict_modes(self, images, texts):
        mu, _ = self.predict(images, texts)
        decoy = mu + np.array([2.0, 0.0, 0.0], np.float32)
        w = np.broadcast_to(np.array([0.1, 0.9], np.float32), mu.shape[:2] + (2,))
        sigma = np.full(mu.shape[:2] + (2,), 0.05, np.float32)
        return w, np.stack([decoy, mu], axis=2), sigma

    def predict_heading(self, images, texts):
        mean, kappa = super().predict_heading(images, texts)
        other = headings.wrap(mean + np.pi).astype(np.float32)
        return np.stack([other, mean], -1), np.stack([kappa, kappa], -1)


@pytest.mark.parametrize("look_around", [1, 4])
def test_a_mixture_faces_as_its_goal_mode_says(kitchen, look_around):
    tasks = station_tasks(kitchen)
    eps = episodes(MixtureHeadingOracle(truth_of(tasks)), kitchen, tasks, look_around)
    s = navigation.summarize(eps)
    assert s["success_rate"] == 1.0 and s["heading_success_rate"] == 1.0
    assert s["heading_error_median_deg"] < 1e-3
