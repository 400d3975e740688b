"""Task obstacles (the paper's Algorithm 1): where a person doing a set of tasks may be.

    regions = [A(task, image) for task in task_set]              predicted (mu, sigma)
    discs   = [disc(mu, sigma_bound * sigma) for each region]     bounded regions
    points  = [discretize(disc) for each disc]
    task_obstacle = convex_hull(points)

A region's ground-plane footprint is the disc of radius sigma_bound * sigma
around its mean (the regions are isotropic: one sigma in every direction). The
hull covers the bounded regions and the floor a person walks over between
them; `TaskObstacle.union` is the bounded regions alone, for callers that
want to keep the in-between floor.

Discretisation is conservative: each disc becomes a regular polygon whose
edges are tangent to the circle (vertices at r / cos(pi / n)), so the polygon,
and hence the hull, contains the whole disc rather than an inscribed polygon
that would cut a sliver off every region. Hull and union are computed by
scipy (ConvexHull) and shapely (buffer, unary_union), not by hand.

Mixture regions (a run with `model.modes` = K > 1): every mode of every task
is a region of its own, and the obstacle bounds them all: the discs of the
modes with weight >= MODE_MIN_WEIGHT (0.05: a mode lighter than that is a
component the model all but switched off; each task keeps its heaviest mode
whatever its weight, so no task drops out) go into the hull and the union.
`task_obstacle` takes mu [T, K, 3], sigma [T, K] and weights [T, K] for them;
with [T, 3] and [T] (one region per task) it is exactly the unimodal algorithm.

Everything here takes (mu, sigma) arrays and is pure geometry; `from_image`
wraps a `slapjax.run.Run` for the whole algorithm from one image. Polygons
are in the egocentric frame of the image (x forward, y left) unless a camera
pose (origin, yaw) is given, then also in the world frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from scipy.spatial import ConvexHull

from slapjax import geometry

SIGMA_BOUND = 2.0  # standard deviations; about 86% of an isotropic 2D Gaussian's mass
NUM_POINTS = 48  # polygon vertices per bounded region
MODE_MIN_WEIGHT = 0.05  # lighter modes of a mixture are left out of the obstacle (module doc)


def _check_regions(mu, sigma) -> tuple[np.ndarray, np.ndarray]:
    mu = np.asarray(mu, np.float64)
    sigma = np.asarray(sigma, np.float64)
    if mu.ndim != 2 or mu.shape[1] not in (2, 3):
        raise ValueError(f"mu must be [T, 2] or [T, 3] (one region per task), got {mu.shape}")
    if sigma.shape != (mu.shape[0],):
        raise ValueError(f"sigma must be [T] = [{mu.shape[0]}], got {sigma.shape}")
    if mu.shape[0] == 0:
        raise ValueError("a task obstacle needs at least one region")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
        raise ValueError(f"regions must be finite with sigma > 0, got mu={mu}, sigma={sigma}")
    return mu[:, :2], sigma


def flatten_modes(mu, sigma, weights, min_weight: float = MODE_MIN_WEIGHT):
    """The discs of a mixture prediction: (mu [N, 2], sigma [N], task [N], weight [N]).

    mu [T, K, 2|3], sigma [T, K], weights [T, K]: the modes with weight >= min_weight, and
    each task's heaviest mode whatever its weight, in task order then mode order.
    """
    mu = np.asarray(mu, np.float64)
    sigma = np.asarray(sigma, np.float64)
    weights = np.asarray(weights, np.float64)
    if mu.ndim != 3 or mu.shape[2] not in (2, 3):
        raise ValueError(f"mixture mu must be [T, K, 2] or [T, K, 3], got {mu.shape}")
    if sigma.shape != mu.shape[:2] or weights.shape != mu.shape[:2]:
        raise ValueError(
            f"mixture sigma and weights must be [T, K] = {list(mu.shape[:2])}, got "
            f"{list(sigma.shape)} and {list(weights.shape)}"
        )
    if mu.shape[0] == 0 or mu.shape[1] == 0:
        raise ValueError("a task obstacle needs at least one region")
    if not np.all(np.isfinite(weights)):
        raise ValueError(f"mode weights must be finite, got {weights}")
    keep = weights >= min_weight
    keep[np.arange(len(weights)), np.argmax(weights, axis=1)] = True
    task = np.nonzero(keep)[0]
    return mu[keep], sigma[keep], task, weights[keep]


def discretize(mu, sigma, sigma_bound: float = SIGMA_BOUND, num_points: int = NUM_POINTS):
    """Points [T, num_points, 2] of each bounded region's circumscribed polygon.

    Region t is the disc of radius sigma_bound * sigma[t] around mu[t, :2];
    its polygon's edges touch the circle, so the polygon contains the disc.
    """
    if num_points < 3:
        raise ValueError(f"num_points must be >= 3, got {num_points}")
    if sigma_bound <= 0:
        raise ValueError(f"sigma_bound must be > 0, got {sigma_bound}")
    centres, sigma = _check_regions(mu, sigma)
    radius = sigma_bound * sigma / np.cos(np.pi / num_points)
    angle = 2 * np.pi * np.arange(num_points) / num_points
    ring = np.stack([np.cos(angle), np.sin(angle)], -1)
    return centres[:, None, :] + radius[:, None, None] * ring[None]


def convex_hull(points) -> np.ndarray:
    """Counter-clockwise hull vertices [V, 2] of points [..., 2] (scipy's Qhull)."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    hull = ConvexHull(pts)
    # For 2D input Qhull lists the vertices counter-clockwise.
    return pts[hull.vertices]


@dataclasses.dataclass
class TaskObstacle:
    """A task obstacle in one egocentric frame, and in the world when its pose is known."""

    hull: np.ndarray  # [V, 2] counter-clockwise vertices, ego frame
    centres: np.ndarray  # [T, 2] region means, ego frame
    radii: np.ndarray  # [T] sigma_bound * sigma
    points: np.ndarray  # [T, P, 2] the discretised bounded regions, ego frame
    sigma_bound: float
    origin: np.ndarray | None = None  # camera centre [3] in the world (None: ego only)
    yaw: float | None = None
    tasks: np.ndarray | None = None  # [T'] the task of each region (a mixture: several per task)
    weights: np.ndarray | None = None  # [T'] each region's mode weight (1 for one region a task)

    # -- shapes --------------------------------------------------------------

    @property
    def polygon(self) -> shapely.Polygon:
        """The hull as a shapely polygon (ego frame)."""
        return shapely.Polygon(self.hull)

    @property
    def union(self) -> shapely.Geometry:
        """The bounded regions' union without the hull's in-between area (ego frame).

        Built from the same discretised polygons as the hull, so it is a subset of it.
        """
        return shapely.union_all([shapely.Polygon(p) for p in self.points])

    @property
    def area(self) -> float:
        return float(self.polygon.area)

    # -- frames --------------------------------------------------------------

    def _require_pose(self):
        if self.origin is None or self.yaw is None:
            raise ValueError("this task obstacle has no camera pose; pass origin and yaw")

    def to_world(self, points_ego) -> np.ndarray:
        """Ego ground-plane points [..., 2] -> world [..., 2] (the camera pose's yaw and origin)."""
        self._require_pose()
        p = np.asarray(points_ego, np.float64)
        p3 = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], -1)
        return geometry.ego_to_world(p3, self.origin, self.yaw)[..., :2]

    @property
    def hull_world(self) -> np.ndarray:
        """[V, 2] hull vertices in the world frame (a rigid motion keeps them a hull)."""
        return self.to_world(self.hull)

    @property
    def polygon_world(self) -> shapely.Polygon:
        return shapely.Polygon(self.hull_world)

    @property
    def union_world(self) -> shapely.Geometry:
        return shapely.union_all([shapely.Polygon(p) for p in self.to_world(self.points)])

    # -- queries -------------------------------------------------------------

    def contains(self, points, world: bool = False, hull: bool = True) -> np.ndarray:
        """bool [...]: points [..., 2] inside (or on) the hull (hull=True) or the union."""
        shape = self.polygon_world if world else self.polygon
        if not hull:
            shape = self.union_world if world else self.union
        p = np.asarray(points, np.float64)
        flat = p.reshape(-1, 2)
        inside = shapely.covers(shape, shapely.points(flat))
        return np.asarray(inside, bool).reshape(p.shape[:-1])


def task_obstacle(
    mu,
    sigma,
    sigma_bound: float = SIGMA_BOUND,
    num_points: int = NUM_POINTS,
    origin=None,
    yaw=None,
    weights=None,
    min_weight: float = MODE_MIN_WEIGHT,
) -> TaskObstacle:
    """Algorithm 1 from predicted regions: mu [T, 2|3] (ego), sigma [T] -> TaskObstacle.

    A mixture: mu [T, K, 2|3], sigma [T, K] and `weights` [T, K]; every mode with weight
    >= min_weight (and each task's heaviest) is a bounded region (`flatten_modes`).
    Pass the image's camera pose (origin [3], yaw) to get world-frame shapes too.
    """
    if np.ndim(mu) == 3:
        if weights is None:
            raise ValueError("a mixture's task obstacle (mu [T, K, 3]) needs weights [T, K]")
        mu, sigma, tasks, kept = flatten_modes(mu, sigma, weights, min_weight)
    else:
        tasks, kept = None, None
    centres, sig = _check_regions(mu, sigma)
    points = discretize(centres, sig, sigma_bound, num_points)
    return TaskObstacle(
        hull=convex_hull(points),
        centres=centres,
        radii=sigma_bound * sig,
        points=points,
        sigma_bound=float(sigma_bound),
        origin=None if origin is None else np.asarray(origin, np.float64),
        yaw=None if yaw is None else float(yaw),
        tasks=np.arange(len(centres)) if tasks is None else tasks,
        weights=np.ones(len(centres)) if kept is None else kept,
    )


def from_image(
    model,
    image_uint8,
    tasks: list[str],
    sigma_bound: float = SIGMA_BOUND,
    num_points: int = NUM_POINTS,
    origin=None,
    yaw=None,
    min_weight: float = MODE_MIN_WEIGHT,
) -> TaskObstacle:
    """Algorithm 1 end to end: one image [H, W, 3] and a task set -> TaskObstacle.

    `model` is a `slapjax.run.Run` (anything with `predict(images, texts)`); one with
    `modes` > 1 answers with `predict_modes(images, texts)` -> (weights [B, T, K],
    mu [B, T, K, 3], sigma [B, T, K]) and the obstacle bounds every mode (`min_weight`).
    """
    if not tasks:
        raise ValueError("from_image needs at least one task")
    images = np.asarray(image_uint8)[None]
    if int(getattr(model, "modes", 1)) > 1:
        w, mu, sigma = model.predict_modes(images, list(tasks))
        return task_obstacle(
            mu[0], sigma[0], sigma_bound, num_points, origin, yaw, w[0], min_weight
        )
    mu, sigma = model.predict(images, list(tasks))
    return task_obstacle(mu[0], sigma[0], sigma_bound, num_points, origin=origin, yaw=yaw)
