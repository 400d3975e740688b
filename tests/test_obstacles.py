"""Task obstacles: the hull covers every bounded region, matches shapely's hull, spans the gap."""

import numpy as np
import pytest
import shapely

from slapjax import geometry, obstacles

MU = np.array([[1.0, 0.5, 1.6], [2.5, -1.0, 1.5], [0.4, -0.7, 1.6]])
SIGMA = np.array([0.2, 0.35, 0.1])


def circle_points(mu, sigma, bound, n, rng):
    """n random points on each bounded circle (exact radius), [T * n, 2]."""
    a = rng.uniform(0, 2 * np.pi, (len(mu), n))
    r = bound * sigma[:, None]
    return np.stack([mu[:, None, 0] + r * np.cos(a), mu[:, None, 1] + r * np.sin(a)], -1).reshape(
        -1, 2
    )


@pytest.mark.parametrize("num_points", [8, 48])
def test_hull_contains_every_bounded_region(num_points):
    rng = np.random.default_rng(0)
    obs = obstacles.task_obstacle(MU, SIGMA, sigma_bound=2.0, num_points=num_points)
    on_circles = circle_points(MU, SIGMA, 2.0, 500, rng)
    # Even an 8-gon per region covers its whole disc: the polygon is circumscribed.
    assert obs.contains(on_circles).all()
    assert obs.contains(on_circles, hull=False).all()
    assert obs.contains(MU[:, :2]).all()
    # ... and only just: a little outside a circle, away from the others, is outside.
    outward = MU[1, :2] + np.array([1.0, 0.0]) * (
        2.0 * SIGMA[1] / np.cos(np.pi / num_points) + 0.01
    )
    assert not obs.contains(outward[None])[0]


def test_hull_matches_shapely_and_a_dense_sampling():
    obs = obstacles.task_obstacle(MU, SIGMA, sigma_bound=1.5)
    # The same points through shapely's (GEOS) hull instead of scipy's (Qhull).
    theirs = shapely.MultiPoint(obs.points.reshape(-1, 2)).convex_hull
    assert obs.polygon.symmetric_difference(theirs).area < 1e-9
    # A hull of many points exactly on the circles differs by the discretisation only.
    dense = shapely.MultiPoint(circle_points(MU, SIGMA, 1.5, 4000, np.random.default_rng(1)))
    gap = 1.5 * SIGMA.max() * (1 / np.cos(np.pi / obstacles.NUM_POINTS) - 1)
    assert obs.polygon.hausdorff_distance(dense.convex_hull) < gap + 1e-3
    assert obs.polygon.is_valid and obs.polygon.exterior.is_ccw


def test_task_obstacle_covers_the_corridor_between_far_tasks():
    obs = obstacles.task_obstacle([[0.0, 0.0], [4.0, 0.0]], [0.2, 0.2], sigma_bound=2.0)
    xs = np.linspace(0, 4, 41)
    for y in (-0.39, 0.0, 0.39):  # the corridor is as wide as the bounded regions
        assert obs.contains(np.stack([xs, np.full_like(xs, y)], -1)).all()
    # The union keeps the in-between floor free; the hull does not.
    assert not obs.contains([[2.0, 0.0]], hull=False)[0]
    assert obs.union.area < obs.area
    assert obs.union.within(obs.polygon.buffer(1e-9))


def test_world_frame_is_the_rigid_motion_of_the_ego_hull():
    origin, yaw = np.array([3.0, 2.0, 1.6]), 0.7
    obs = obstacles.task_obstacle(MU, SIGMA, origin=origin, yaw=yaw)
    world_pts = geometry.ego_to_world(
        np.concatenate([obs.points, np.zeros(obs.points.shape[:-1] + (1,))], -1), origin, yaw
    )[..., :2]
    theirs = shapely.MultiPoint(world_pts.reshape(-1, 2)).convex_hull
    assert obs.polygon_world.symmetric_difference(theirs).area < 1e-9
    assert obs.polygon_world.area == pytest.approx(obs.area)
    mean_world = geometry.ego_to_world(MU, origin, yaw)[:, :2]
    assert obs.contains(mean_world, world=True).all()
    with pytest.raises(ValueError, match="no camera pose"):
        _ = obstacles.task_obstacle(MU, SIGMA).hull_world


def test_bad_regions_are_named():
    with pytest.raises(ValueError, match="sigma must be"):
        obstacles.task_obstacle(MU, SIGMA[:2])
    with pytest.raises(ValueError, match="sigma > 0"):
        obstacles.task_obstacle(MU, [0.1, 0.0, 0.1])
    with pytest.raises(ValueError, match="mu must be"):
        obstacles.task_obstacle(np.zeros(3), [0.1])
    with pytest.raises(ValueError, match="num_points"):
        obstacles.discretize(MU, SIGMA, num_points=2)


class FakeModel:
    """Predicts fixed regions per text, from any image."""

    def __init__(self, regions):
        self.regions = regions

    def predict(self, images, texts):
        mu = np.array([[self.regions[t][0] for t in texts]] * len(images), np.float32)
        sigma = np.array([[self.regions[t][1] for t in texts]] * len(images), np.float32)
        return mu, sigma


def test_from_image_runs_algorithm_1_on_a_model():
    model = FakeModel(
        {"preheat the oil": ([1.0, 1.0, 1.6], 0.2), "wash the dishes": ([3.0, -1.0, 1.6], 0.3)}
    )
    image = np.zeros((16, 16, 3), np.uint8)
    obs = obstacles.from_image(
        model, image, ["preheat the oil", "wash the dishes"], origin=[0, 0, 1.6], yaw=0.0
    )
    assert obs.contains([[1.0, 1.0], [3.0, -1.0], [2.0, 0.0]]).all()
    np.testing.assert_allclose(obs.hull_world, obs.hull, atol=1e-12)


def test_a_planned_path_of_one_point_is_a_geometry_the_obstacle_demo_can_measure():
    # The goal in the start's own cell plans a path of one point, which shapely's LineString
    # refuses (GEOSException: the obstacle demo crashed on such a run).
    from slapjax.navigation import task_obstacles

    box = shapely.box(0, 0, 3, 3)
    point = task_obstacles._line(np.array([[1.0, 2.0]]))
    assert point.intersection(box).length == 0.0 and point.intersects(box)
    line = task_obstacles._line(np.array([[1.0, 2.0], [5.0, 2.0]]))
    assert line.intersection(box).length == pytest.approx(2.0)
    with pytest.raises(shapely.errors.GEOSException):
        shapely.LineString(np.array([[1.0, 2.0]]))
