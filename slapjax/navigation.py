"""Task-directed navigation in the synthetic kitchens (the paper's section V).

    make navigate EXP=synthetic
    python -m slapjax navigate --exp synthetic [--workdir runs/synthetic] [--episodes 100] \
        [--seed 0] [--out runs/synthetic/navigation]

An episode: a robot stands where a person could work (by default another
station's standing spot, facing it, like the demonstrations' still frames;
`--start free`: any free pose and heading) in a held-in kitchen and is given
an unseen task. It renders its own egocentric view (the kitchens'
renderer, camera at head height with a slight downward pitch, as the training
frames are), predicts the task's region with the trained model, picks as goal
the reachable cell nearest the predicted mean, and plans a collision-free path
to it on an occupancy grid. The kitchens' ground truth
(`synth_ground_truth.json`, see `slapjax.sim.world` for its kitchens)
gives the boxes; the truth for a task is its region in the dataset's task
table (`tasks.json`: the Gaussian fitted to where the person stood).

The grid. Obstacles are the boxes a robot can run into (every box reaching
below 1.2 m, as `Kitchen.occupancy` counts them: stations, fillers, the table)
and the walls. A cell is passable when its centre is at least
`radius + margin` from every obstacle, measured exactly against the boxes'
rectangles, not against rasterised cells; `margin` is half a diagonal step, so
the straight segment between two passable neighbours keeps at least `radius`
of clearance (distance to a convex box shrinks by at most half a segment's
length between its ends). Paths are shortest 8-connected paths (no corner
cutting) found with scipy.sparse.csgraph's Dijkstra; one run from the start
gives the path to the chosen goal and the shortest path to the true region.
Each path is then checked exactly (shapely distances from the polyline to
every box and the walls); a collision is clearance below the robot radius.

Metrics (navigation.json, navigation.md):
  * success: the path ends within max(sigma_true, 0.3 m) of the true region's
    mean on the ground plane. The synthetic regions are tight (sigma of a few
    centimetres), so 0.3 m, about a robot's radius, is what "at the task" means.
  * SPL (success weighted by path length): mean of S * l / max(p, l), with p
    the path's length and l the shortest path from the start to the success
    disc (on the same grid, so the grid's metric cancels).
  * path ratio p / l over successful episodes, final distance to the true mean,
    the predicted region's error, and collisions (must be 0).

A task obstacle (`slapjax.obstacles`) can be passed as a region to avoid: the
cells within the robot radius of it are blocked.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np
import shapely
from scipy import sparse
from scipy.sparse import csgraph
from tqdm import tqdm

from slapjax import files, geometry, obstacles

ROBOT_RADIUS = 0.25  # m; the synthetic person's radius, a little under a Fetch base's
CAMERA_HEIGHT = 1.6  # m; used when the ground truth has no head height
CAMERA_PITCH = 0.35  # rad down: what the synthetic person's head does while still between stations
SUCCESS_RADIUS = 0.3  # m
MIN_START_DISTANCE = 1.0  # m from the true region's mean, so no episode starts at the goal
FLOOR_BOX_TOP = 1.2  # m: boxes starting below this are obstacles (as Kitchen.occupancy)
GROUND_TRUTH = "synth_ground_truth.json"


class NavigationError(ValueError):
    pass


# =============================================================================
# Ground truth
# =============================================================================


def find_ground_truth(root: str) -> str:
    """The ground-truth file of a synthetic root: ROOT/ or ROOT/egoexo/ (`synthetic.ensure_data`)."""
    for path in (os.path.join(root, GROUND_TRUTH), os.path.join(root, "egoexo", GROUND_TRUTH)):
        if os.path.isfile(path):
            return path
    raise NavigationError(
        f"{root}: no {GROUND_TRUTH} in it or in its egoexo/ folder; navigation needs the "
        "synthetic kitchens (python -m data_pipeline synth)"
    )


@dataclasses.dataclass
class GroundTruth:
    kitchens: dict  # kitchen key -> slapjax.sim.world.Kitchen
    heights: dict  # kitchen key -> camera height (the kitchen's mean head height, m)
    keysteps: dict  # keystep unique id (str) -> {"name", "description", "kind" (station kind)}


def load_kitchens(root: str) -> GroundTruth:
    """The synthetic kitchens, their head heights and the keystep table from the ground truth."""
    from slapjax.sim import world

    path = find_ground_truth(root)
    try:
        with open(path) as f:
            truth = json.load(f)
        entries = truth["kitchens"]
        keysteps = dict(truth.get("keysteps", {}))
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise NavigationError(f"{path}: unreadable ground truth ({e!r})") from e
    kitchens, heights = {}, {}
    for key, d in entries.items():
        try:
            kitchens[key] = world.Kitchen.from_json(key, d)
        except ValueError as e:
            raise NavigationError(f"{path}: {e}") from e
        # Standing spots carry the kitchen's mean head height as their z.
        zs = [s["stand"][2] for s in d.get("stations", {}).values() if len(s.get("stand", [])) > 2]
        heights[key] = float(np.mean(zs)) if zs else CAMERA_HEIGHT
    return GroundTruth(kitchens, heights, keysteps)


# =============================================================================
# The occupancy grid
# =============================================================================


@dataclasses.dataclass
class Grid:
    """Cells of a rectangular room [0, Lx] x [0, Ly]; cell (j, i) has centre ((i+.5) r, (j+.5) r)."""

    size: np.ndarray  # [2] room extent (Lx, Ly), metres
    boxes: np.ndarray  # [N, 4] obstacle rectangles (x0, y0, x1, y1)
    resolution: float
    radius: float  # robot footprint radius
    clearance: (
        np.ndarray
    )  # [ny, nx] exact distance from each cell centre to the nearest obstacle or wall
    blocked: np.ndarray | None = None  # [ny, nx] extra blocked cells (a region to avoid)

    @property
    def margin(self) -> float:
        # Half a diagonal step: see the module docstring.
        return self.resolution * np.sqrt(2) / 2

    @property
    def shape(self) -> tuple[int, int]:
        return self.clearance.shape

    @property
    def occupied(self) -> np.ndarray:
        """Cells whose centre lies inside an obstacle (the un-inflated grid)."""
        return self.clearance <= 0

    @property
    def passable(self) -> np.ndarray:
        """Cells a robot centre may occupy: obstacles inflated by radius + margin, minus `blocked`."""
        ok = self.clearance >= self.radius + self.margin
        return ok if self.blocked is None else ok & ~self.blocked

    def centres(self) -> np.ndarray:
        """[ny, nx, 2] cell centres (x, y)."""
        ny, nx = self.shape
        xs = (np.arange(nx) + 0.5) * self.resolution
        ys = (np.arange(ny) + 0.5) * self.resolution
        return np.stack(np.meshgrid(xs, ys), -1)

    def cell(self, xy) -> tuple[int, int]:
        """(j, i) of the cell holding point xy (clipped to the grid)."""
        ny, nx = self.shape
        i = int(np.clip(np.floor(xy[0] / self.resolution), 0, nx - 1))
        j = int(np.clip(np.floor(xy[1] / self.resolution), 0, ny - 1))
        return j, i

    def centre(self, cell) -> np.ndarray:
        return (np.array([cell[1], cell[0]], np.float64) + 0.5) * self.resolution

    def avoiding(self, region) -> Grid:
        """This grid with every cell within `radius + margin` of `region` (a shapely shape, world) blocked."""
        keep_out = shapely.buffer(region, self.radius + self.margin)
        pts = shapely.points(self.centres().reshape(-1, 2))
        inside = np.asarray(shapely.covers(keep_out, pts), bool).reshape(self.shape)
        blocked = inside if self.blocked is None else (self.blocked | inside)
        return dataclasses.replace(self, blocked=blocked)


def _clearance(size, boxes, resolution) -> np.ndarray:
    """Exact distance from every cell centre to the nearest box rectangle or wall (0 inside a box)."""
    Lx, Ly = float(size[0]), float(size[1])
    nx, ny = int(np.ceil(Lx / resolution - 1e-9)), int(np.ceil(Ly / resolution - 1e-9))
    x = (np.arange(nx) + 0.5) * resolution
    y = (np.arange(ny) + 0.5) * resolution
    X, Y = np.meshgrid(x, y)
    d = np.minimum(np.minimum(X, Lx - X), np.minimum(Y, Ly - Y))
    for x0, y0, x1, y1 in np.asarray(boxes, np.float64).reshape(-1, 4):
        dx = np.maximum(np.maximum(x0 - X, X - x1), 0)
        dy = np.maximum(np.maximum(y0 - Y, Y - y1), 0)
        d = np.minimum(d, np.hypot(dx, dy))
    return np.maximum(d, 0)


def grid_from_boxes(size, boxes, resolution: float = 0.05, radius: float = ROBOT_RADIUS) -> Grid:
    """A grid for a room of `size` (Lx, Ly) with rectangular obstacles [N, 4] (x0, y0, x1, y1)."""
    size = np.asarray(size, np.float64)[:2]
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if np.any(size <= 0) or resolution <= 0 or radius < 0:
        raise NavigationError(f"bad grid: size={size}, resolution={resolution}, radius={radius}")
    return Grid(size, boxes, float(resolution), float(radius), _clearance(size, boxes, resolution))


def grid_from_occupancy(occupied, resolution: float, radius: float = ROBOT_RADIUS) -> Grid:
    """A grid from a hand-made boolean occupancy [ny, nx]; each occupied cell is a square obstacle."""
    occ = np.asarray(occupied, bool)
    ny, nx = occ.shape
    j, i = np.nonzero(occ)
    boxes = np.stack([i, j, i + 1, j + 1], -1).astype(np.float64) * resolution
    return grid_from_boxes((nx * resolution, ny * resolution), boxes, resolution, radius)


def grid_from_kitchen(kitchen, resolution: float = 0.05, radius: float = ROBOT_RADIUS) -> Grid:
    """The grid of a `slapjax.sim.world.Kitchen` (its floor boxes and walls)."""
    boxes = [[b.lo[0], b.lo[1], b.hi[0], b.hi[1]] for b in kitchen.boxes if b.lo[2] < FLOOR_BOX_TOP]
    return grid_from_boxes(kitchen.size[:2], boxes, resolution, radius)


# =============================================================================
# Planning
# =============================================================================


@dataclasses.dataclass
class PlanResult:
    reachable: bool
    reason: str = ""  # why not, when not reachable
    path: np.ndarray | None = None  # [K, 2] cell centres from the start to the goal (world xy)
    length: float = float("inf")  # metres along the path
    goal: np.ndarray | None = None  # [2] the goal cell's centre


_STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))  # half of the 8 neighbours; edges are undirected


class Planner:
    """Shortest paths on a grid's passable cells (8-connected, no corner cutting)."""

    def __init__(self, grid: Grid):
        self.grid = grid
        ok = grid.passable
        ny, nx = ok.shape
        index = np.arange(ny * nx).reshape(ny, nx)
        rows, cols, weights = [], [], []
        for dj, di in _STEPS:
            # Pairs (a, a + (dj, di)) with both ends on the grid.
            a = (slice(0, ny - dj), slice(max(0, -di), nx - max(0, di)))
            b = (slice(dj, ny), slice(max(0, di), nx - max(0, -di)))
            edge = ok[a] & ok[b]
            if dj and di:
                # A diagonal step needs both cells it passes between.
                side1 = ok[(slice(0, ny - dj), b[1])]
                side2 = ok[(slice(dj, ny), a[1])]
                edge &= side1 & side2
            rows.append(index[a][edge])
            cols.append(index[b][edge])
            weights.append(np.full(int(edge.sum()), np.hypot(dj, di) * grid.resolution))
        rows, cols, weights = map(np.concatenate, (rows, cols, weights))
        self.graph = sparse.csr_matrix((weights, (rows, cols)), shape=(ny * nx, ny * nx))
        self._source = None

    def distances_from(self, start_xy) -> np.ndarray:
        """[ny, nx] path length from the start's cell to every cell (inf: unreachable)."""
        s = self.grid.cell(start_xy)
        if not self.grid.passable[s]:
            return np.full(self.grid.shape, np.inf)
        src = s[0] * self.grid.shape[1] + s[1]
        if self._source is None or self._source[0] != src:
            dist, pred = csgraph.dijkstra(
                self.graph, directed=False, indices=src, return_predecessors=True
            )
            self._source = (src, dist.reshape(self.grid.shape), pred)
        return self._source[1]

    def _start_problem(self, start_xy) -> str:
        s = self.grid.cell(start_xy)
        if not self.grid.passable[s]:
            c = self.grid.clearance[s]
            if self.grid.blocked is not None and self.grid.blocked[s]:
                return f"start {np.round(start_xy, 3).tolist()} is inside the region to avoid"
            return (
                f"start {np.round(start_xy, 3).tolist()} is {c:.2f} m from an obstacle, under the "
                f"robot radius plus margin ({self.grid.radius + self.grid.margin:.2f} m)"
            )
        return ""

    def plan(self, start_xy, goal_xy) -> PlanResult:
        """Shortest path from the start's cell to the goal's cell, or why there is none."""
        problem = self._start_problem(start_xy)
        if problem:
            return PlanResult(False, problem)
        g = self.grid.cell(goal_xy)
        if not self.grid.passable[g]:
            why = (
                "inside the region to avoid"
                if (self.grid.blocked is not None and self.grid.blocked[g])
                else f"{self.grid.clearance[g]:.2f} m from an obstacle, under radius plus margin"
            )
            return PlanResult(False, f"goal {np.round(goal_xy, 3).tolist()} is {why}")
        dist = self.distances_from(start_xy)
        if not np.isfinite(dist[g]):
            return PlanResult(
                False, f"goal {np.round(goal_xy, 3).tolist()} is not connected to the start"
            )
        pred = self._source[2]
        nx = self.grid.shape[1]
        node, nodes = g[0] * nx + g[1], []
        while node >= 0:
            nodes.append(node)
            node = pred[node]
        cells = np.array(nodes[::-1])
        path = (np.stack([cells % nx, cells // nx], -1) + 0.5) * self.grid.resolution
        return PlanResult(True, "", path, float(dist[g]), self.grid.centre(g))

    def nearest_reachable(self, start_xy, target_xy, within: float = np.inf):
        """(cell centre [2], distance to target) of the reachable cell nearest `target_xy`.

        Only cells within `within` metres of the target count; None when there is none.
        """
        dist = self.distances_from(start_xy)
        reach = np.isfinite(dist)
        if not reach.any():
            return None
        d = np.linalg.norm(self.grid.centres() - np.asarray(target_xy, np.float64)[:2], axis=-1)
        d = np.where(reach & (d <= within), d, np.inf)
        k = np.unravel_index(int(np.argmin(d)), d.shape)
        return (self.grid.centre(k), float(d[k])) if np.isfinite(d[k]) else None

    def shortest_to_disc(self, start_xy, centre_xy, radius: float) -> float:
        """Length of the shortest path from the start to any cell within `radius` of a point."""
        dist = self.distances_from(start_xy)
        d = np.linalg.norm(self.grid.centres() - np.asarray(centre_xy, np.float64)[:2], axis=-1)
        inside = dist[d <= radius]
        return float(inside.min()) if inside.size else float("inf")


def path_clearance(path, grid: Grid) -> float:
    """Exact smallest distance from a polyline [K, 2] to the grid's boxes and walls (metres)."""
    path = np.asarray(path, np.float64)
    line = shapely.LineString(path) if len(path) > 1 else shapely.Point(path[0])
    walls = np.min(np.concatenate([path, grid.size[None] - path], -1))
    if len(grid.boxes) == 0:
        return float(walls)
    rects = shapely.box(grid.boxes[:, 0], grid.boxes[:, 1], grid.boxes[:, 2], grid.boxes[:, 3])
    return float(min(walls, np.min(shapely.distance(line, rects))))


def collides(path, grid: Grid) -> bool:
    """Whether a robot of the grid's radius following `path` touches an obstacle (exact),
    or whether the path leaves the inflated grid's passable cells."""
    if path_clearance(path, grid) < grid.radius - 1e-9:
        return True
    cells = np.floor(np.asarray(path) / grid.resolution).astype(int)
    ok = grid.clearance >= grid.radius + grid.margin
    return not bool(ok[cells[:, 1], cells[:, 0]].all())


# =============================================================================
# The robot's view and one episode
# =============================================================================


def robot_camera(xy, yaw: float, height: float = CAMERA_HEIGHT, pitch: float = CAMERA_PITCH):
    """T_world_rgb [4, 4] of the robot's upright camera (x right, y down, z forward)."""
    from slapjax.sim import motion

    T = np.eye(4)
    T[:3, :3] = motion.camera_rotation(yaw, pitch, 0.0)
    T[:3, 3] = [xy[0], xy[1], height]
    return T


@dataclasses.dataclass
class Episode:
    kitchen: str
    task_index: int
    task: str
    start: np.ndarray  # [2]
    start_yaw: float
    true_mean: np.ndarray  # [2] world
    true_sigma: float
    pred_mean: np.ndarray  # [2] world
    pred_sigma: float
    goal_in_region: bool  # the goal cell lies within sigma_bound * sigma of the predicted mean
    plan: PlanResult
    shortest: float  # shortest path to the success disc
    shortest_path: np.ndarray | None
    final_distance: float
    success: bool
    collision: bool
    clearance: float
    image: np.ndarray | None = None

    def summary(self) -> dict:
        p = self.plan.length if self.plan.reachable else None
        return {
            "kitchen": self.kitchen,
            "task_index": self.task_index,
            "task": self.task,
            "start": np.round(self.start, 3).tolist(),
            "start_yaw": round(self.start_yaw, 4),
            "true_mean": np.round(self.true_mean, 3).tolist(),
            "true_sigma": round(self.true_sigma, 4),
            "pred_mean": np.round(self.pred_mean, 3).tolist(),
            "pred_sigma": round(self.pred_sigma, 4),
            "pred_error": round(float(np.linalg.norm(self.pred_mean - self.true_mean)), 4),
            "goal_in_region": self.goal_in_region,
            "reachable": self.plan.reachable,
            "reason": self.plan.reason,
            "path_length": None if p is None else round(p, 4),
            "shortest_length": round(self.shortest, 4),
            "final_distance": round(self.final_distance, 4),
            "success": self.success,
            "spl": round(spl_term(self.success, p, self.shortest), 4),
            "collision": self.collision,
            "clearance": round(self.clearance, 4),
        }


def spl_term(success: bool, path_length, shortest: float) -> float:
    if not success or path_length is None:
        return 0.0
    return float(shortest / max(path_length, shortest, 1e-9))


def success_radius(true_sigma: float) -> float:
    return max(float(true_sigma), SUCCESS_RADIUS)


def run_episode(
    model,
    kitchen,
    planner: Planner,
    *,
    task: str,
    task_index: int,
    true_mean,
    true_sigma: float,
    start_xy,
    start_yaw: float,
    image_size: int,
    camera_height: float = CAMERA_HEIGHT,
    sigma_bound: float = obstacles.SIGMA_BOUND,
    render=None,
    keep_image: bool = False,
) -> Episode:
    """One episode: view -> predicted region -> goal -> path -> checks.

    `render(kitchen, T_world_rgb, image_size) -> uint8 [S, S, 3]` defaults to the
    synthetic renderer; `model` is anything with `predict(images, texts)`.
    """
    if render is None:
        from slapjax.sim.render import render_view as render
    T = robot_camera(start_xy, start_yaw, camera_height)
    image = render(kitchen, T, image_size)
    origin, yaw = geometry.ego_frame(T)
    mu, sigma = model.predict(np.asarray(image)[None], [task])
    pred_mean = geometry.ego_to_world(np.asarray(mu[0, 0], np.float64), origin, yaw)[:2]
    pred_sigma = float(sigma[0, 0])
    true_mean = np.asarray(true_mean, np.float64)[:2]

    # The goal: the reachable cell nearest the predicted mean (inside the region when one is).
    found = planner.nearest_reachable(start_xy, pred_mean)
    if found is None:
        plan = PlanResult(False, planner._start_problem(start_xy) or "no reachable cell")
        goal_in_region = False
    else:
        goal, d_goal = found
        goal_in_region = d_goal <= sigma_bound * pred_sigma
        plan = planner.plan(start_xy, goal)

    r_succ = success_radius(true_sigma)
    shortest = planner.shortest_to_disc(start_xy, true_mean, r_succ)
    best = planner.nearest_reachable(start_xy, true_mean, within=r_succ)
    shortest_path = None
    if best is not None:
        # The cell of the disc nearest in path length, not in straight line.
        dist = planner.distances_from(start_xy)
        d = np.linalg.norm(planner.grid.centres() - true_mean, axis=-1)
        k = np.unravel_index(int(np.argmin(np.where(d <= r_succ, dist, np.inf))), d.shape)
        shortest_path = planner.plan(start_xy, planner.grid.centre(k)).path

    if plan.reachable:
        final = float(np.linalg.norm(plan.path[-1] - true_mean))
        collision = collides(plan.path, planner.grid)
        clearance = path_clearance(plan.path, planner.grid)
    else:
        final, collision, clearance = float("inf"), False, float("nan")
    return Episode(
        kitchen=kitchen.key,
        task_index=int(task_index),
        task=task,
        start=np.asarray(start_xy, np.float64)[:2],
        start_yaw=float(start_yaw),
        true_mean=true_mean,
        true_sigma=float(true_sigma),
        pred_mean=pred_mean,
        pred_sigma=pred_sigma,
        goal_in_region=bool(goal_in_region),
        plan=plan,
        shortest=shortest,
        shortest_path=shortest_path,
        final_distance=final,
        success=bool(plan.reachable and final <= r_succ),
        collision=bool(collision),
        clearance=clearance,
        image=np.asarray(image) if keep_image else None,
    )


def sample_start(planner: Planner, true_mean, r_succ: float, rng, tries: int = 200):
    """A random passable cell centre connected to the true region and away from it, and a yaw."""
    ok = np.argwhere(planner.grid.passable)
    if len(ok) == 0:
        return None
    for _ in range(tries):
        cell = tuple(ok[int(rng.integers(len(ok)))])
        xy = planner.grid.centre(cell)
        if np.linalg.norm(xy - np.asarray(true_mean)[:2]) < MIN_START_DISTANCE:
            continue
        if np.isfinite(planner.shortest_to_disc(xy, true_mean, r_succ)):
            return xy, float(rng.uniform(-np.pi, np.pi))
    return None


def sample_station_start(
    planner: Planner,
    kitchen,
    true_mean,
    r_succ: float,
    rng,
    jitter: float = 0.1,
    yaw_jitter: float = 0.3,
):
    """A start where a person would stand: another station's spot, facing that station.

    The demonstrations only hold still frames of people working at stations, so
    these are the views the model was trained on; a random pose on the open
    floor (`sample_start`) shows the room from places no demonstration stood.
    The spot and heading are jittered so that episodes do not repeat views.
    """
    names = list(kitchen.stations)
    for i in rng.permutation(len(names)):
        station = kitchen.stations[names[int(i)]]
        xy = np.asarray(station.stand, np.float64)[:2] + rng.uniform(-jitter, jitter, 2)
        if np.linalg.norm(xy - np.asarray(true_mean)[:2]) < MIN_START_DISTANCE:
            continue
        found = planner.nearest_reachable(xy, xy, within=0.2)
        if found is None:
            continue
        xy = np.asarray(found[0], np.float64)
        if np.isfinite(planner.shortest_to_disc(xy, true_mean, r_succ)):
            return xy, station.facing_yaw() + float(rng.uniform(-yaw_jitter, yaw_jitter))
    return None


START_MODES = ("station", "free")


def run_episodes(
    model,
    kitchens: dict,
    heights: dict,
    tasks: list[dict],
    *,
    episodes: int,
    seed: int,
    image_size: int,
    radius: float = ROBOT_RADIUS,
    render=None,
    keep_images: int = 0,
    progress: bool = True,
    start_mode: str = "station",
) -> list[Episode]:
    """`episodes` episodes over (kitchen, task) drawn at random from `tasks` (task-table rows).

    `start_mode`: "station" starts at another station's standing spot facing it
    (`sample_station_start`), "free" anywhere on the free floor with any heading.
    """
    if start_mode not in START_MODES:
        raise NavigationError(f"start mode must be one of {START_MODES}, got {start_mode!r}")
    tasks = [t for t in tasks if t["kitchen"] in kitchens]
    if not tasks:
        raise NavigationError("no task of the task table is in a kitchen of the ground truth")
    rng = np.random.default_rng(seed)
    planners: dict[str, Planner] = {}
    out = []
    bar = tqdm(total=episodes, desc="navigation episodes", disable=not progress)
    attempts = 0
    while len(out) < episodes:
        attempts += 1
        if attempts > 20 * episodes + 100:
            raise NavigationError(
                f"only {len(out)} of {episodes} episodes could be started (no free start "
                "connected to the true regions)"
            )
        t = tasks[int(rng.integers(len(tasks)))]
        kitchen = kitchens[t["kitchen"]]
        if kitchen.key not in planners:
            planners[kitchen.key] = Planner(grid_from_kitchen(kitchen, radius=radius))
        planner = planners[kitchen.key]
        r_succ = success_radius(t["sigma"])
        if start_mode == "station":
            start = sample_station_start(planner, kitchen, t["mean"], r_succ, rng)
        else:
            start = sample_start(planner, t["mean"], r_succ, rng)
        if start is None:
            continue
        out.append(
            run_episode(
                model,
                kitchen,
                planner,
                task=t["description"],
                task_index=t["index"],
                true_mean=t["mean"],
                true_sigma=t["sigma"],
                start_xy=start[0],
                start_yaw=start[1],
                image_size=image_size,
                camera_height=heights.get(kitchen.key, CAMERA_HEIGHT),
                render=render,
                keep_image=len(out) < keep_images,
            )
        )
        bar.update(1)
    bar.close()
    return out


def summarize(episodes: list[Episode]) -> dict:
    rows = [e.summary() for e in episodes]
    n = len(rows)
    ok = [r for r in rows if r["success"]]
    ratios = [r["path_length"] / r["shortest_length"] for r in ok if r["shortest_length"] > 0]
    finals = np.array([r["final_distance"] for r in rows if r["reachable"]])
    errors = np.array([r["pred_error"] for r in rows])
    return {
        "episodes": n,
        "success_rate": len(ok) / n if n else 0.0,
        "spl": float(np.mean([r["spl"] for r in rows])) if n else 0.0,
        "success_rate_0.5m": float(np.sum(finals <= 0.5) / n) if n else 0.0,
        "reachable_rate": float(np.mean([r["reachable"] for r in rows])) if n else 0.0,
        "goal_in_region_rate": float(np.mean([r["goal_in_region"] for r in rows])) if n else 0.0,
        "path_ratio_mean": float(np.mean(ratios)) if ratios else None,
        "path_ratio_median": float(np.median(ratios)) if ratios else None,
        "final_distance_median": float(np.median(finals)) if finals.size else None,
        "pred_error_median": float(np.median(errors)) if n else None,
        "pred_error_mean": float(np.mean(errors)) if n else None,
        "collisions": int(sum(r["collision"] for r in rows)),
        "min_clearance": float(np.nanmin([r["clearance"] for r in rows])) if finals.size else None,
    }


# =============================================================================
# Task obstacle demo
# =============================================================================

# The paper's task set, with the station kind each task happens at in the synthetic kitchens.
TASK_SET = (("preheat the oil", "stove"), ("wash the dishes", "sink"))
_STOP = {
    "the",
    "a",
    "an",
    "in",
    "on",
    "of",
    "to",
    "and",
    "with",
    "at",
    "by",
    "from",
    "your",
    "under",
}


def _words(text: str) -> set[str]:
    return {w for w in "".join(c if c.isalnum() else " " for c in text.lower()).split()} - _STOP


def _overlap(a: str, b: str) -> int:
    """Shared words of two texts, a word matching any word it contains or is contained in."""
    wb = _words(b)
    return sum(any(x in y or y in x for y in wb) for x in _words(a) if len(x) >= 3)


def nearest_keystep_tasks(task_set, tasks_here: list[dict], keysteps: dict) -> list[dict]:
    """For each (text, station kind): the kitchen's task of that kind sharing most words with it.

    The synthetic keysteps don't include the paper's strings verbatim ("preheat the
    oil" is closest to "Heat oil in the skillet on the stove"), so the task obstacle
    is built from these, and their regions are the truth it is drawn against.
    """
    out = []
    for text, kind in task_set:
        here = [t for t in tasks_here if keysteps.get(str(t["task_id"]), {}).get("kind") == kind]
        if not here:
            raise NavigationError(f"no {kind} task in kitchen {tasks_here[0]['kitchen']!r}")
        out.append(
            max(here, key=lambda t, text=text: (_overlap(text, t["description"]), -t["index"]))
        )
    return out


def obstacle_demo(
    model,
    kitchen,
    nearest: list[dict],
    *,
    image_size: int,
    height: float,
    radius: float = ROBOT_RADIUS,
    render=None,
    texts=None,
    sigma_bound: float = obstacles.SIGMA_BOUND,
) -> dict:
    """A task obstacle from a robot view in `kitchen`, and a path that goes around it.

    nearest: task-table rows of the task set (see `nearest_keystep_tasks`); the model
    is given `texts` (default: their descriptions). The view: from the kitchen's
    open-floor start cell, facing the midpoint of the tasks' true regions. The path:
    among random goals, the one whose direct path crosses the obstacle most, planned
    again with the obstacle as a region to avoid (from the nearest cell outside it
    when the robot stands inside it).
    """
    if render is None:
        from slapjax.sim.render import render_view as render
    texts = [t["description"] for t in nearest] if texts is None else list(texts)
    target = np.mean([np.asarray(t["mean"])[:2] for t in nearest], 0)
    grid = grid_from_kitchen(kitchen, radius=radius)
    planner = Planner(grid)
    view = grid.centre(grid.cell(kitchen.start))
    yaw = float(np.arctan2(*(target - view)[::-1]))
    T = robot_camera(view, yaw, height)
    image = render(kitchen, T, image_size)
    origin, ego_yaw = geometry.ego_frame(T)
    obstacle = obstacles.from_image(model, image, texts, sigma_bound, origin=origin, yaw=ego_yaw)
    avoid_grid = grid.avoiding(obstacle.polygon_world)
    avoid = Planner(avoid_grid)
    start = view
    if not avoid_grid.passable[grid.cell(view)]:
        free = np.argwhere(avoid_grid.passable)
        if len(free):
            d = np.linalg.norm((free[:, ::-1] + 0.5) * grid.resolution - view, axis=-1)
            start = grid.centre(tuple(free[int(np.argmin(d))]))
    best = None
    ok = np.argwhere(avoid_grid.passable)
    rng = np.random.default_rng(0)
    for cell in ok[rng.choice(len(ok), size=min(len(ok), 150), replace=False)]:
        goal = grid.centre(tuple(cell))
        direct = planner.plan(start, goal)
        around = avoid.plan(start, goal)
        if not (direct.reachable and around.reachable):
            continue
        crossing = shapely.LineString(direct.path).intersection(obstacle.polygon_world).length
        if best is None or crossing > best[0]:
            best = (crossing, direct, around)
    if best is not None and best[0] <= 0:
        best = None  # no path crosses it: nothing to go around
    return {
        "texts": texts,
        "true": [(np.asarray(t["mean"])[:2], float(t["sigma"])) for t in nearest],
        "obstacle": obstacle,
        "view": view,
        "start": start,
        "yaw": yaw,
        "image": np.asarray(image),
        "grid": grid,
        "direct": None if best is None else best[1],
        "around": None if best is None else best[2],
        "collision": None if best is None else collides(best[2].path, grid),
        "enters_obstacle": None
        if best is None
        else bool(shapely.LineString(best[2].path).intersects(obstacle.polygon_world)),
    }


# =============================================================================
# Plots and reports
# =============================================================================


def _draw_kitchen(ax, kitchen, grid: Grid):
    import matplotlib.patches as mpatches

    Lx, Ly = grid.size
    inflated = ~(grid.clearance >= grid.radius + grid.margin)
    ax.imshow(
        np.where(inflated, 0.88, 1.0),
        cmap="gray",
        vmin=0,
        vmax=1,
        origin="lower",
        extent=(0, Lx, 0, Ly),
        interpolation="nearest",
    )
    for b in kitchen.boxes:
        if b.lo[2] >= FLOOR_BOX_TOP:
            continue
        colour = b.material.rgb if b.station else (0.55, 0.55, 0.55)
        ax.add_patch(
            mpatches.Rectangle(
                b.lo[:2],
                *(b.hi[:2] - b.lo[:2]),
                facecolor=colour,
                edgecolor="k",
                lw=0.5,
                alpha=0.85,
            )
        )
    for name, st in kitchen.stations.items():
        c = st.centre
        ax.text(
            c[0],
            c[1],
            name.replace("_", "\n"),
            ha="center",
            va="center",
            fontsize=6,
            color="k",
            bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.7, lw=0),
        )
    ax.add_patch(mpatches.Rectangle((0, 0), Lx, Ly, fill=False, edgecolor="k", lw=2))
    ax.add_patch(
        mpatches.Rectangle((0, 0), 0, 0, color="0.88", label=f"inflated by {grid.radius:g} m robot")
    )
    ax.set_xlim(-0.1, Lx + 0.1)
    ax.set_ylim(-0.1, Ly + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _circle(ax, centre, r, **kw):
    import matplotlib.patches as mpatches

    ax.add_patch(mpatches.Circle(tuple(centre), r, **kw))


def plot_episode(e: Episode, kitchen, grid: Grid, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 5.2))
    ax = fig.add_axes([0.06, 0.1, 0.62, 0.8])
    _draw_kitchen(ax, kitchen, grid)
    if e.shortest_path is not None:
        ax.plot(
            *e.shortest_path.T, "--", color="tab:green", lw=1.2, label="shortest to true region"
        )
    if e.plan.reachable:
        ax.plot(*e.plan.path.T, "-", color="tab:blue", lw=2, label="robot path")
        ax.plot(*e.plan.goal, "s", color="tab:blue", ms=6, label="goal")
    _circle(
        ax,
        e.true_mean,
        success_radius(e.true_sigma),
        fill=False,
        ec="tab:green",
        lw=1.5,
        label="success disc (true)",
    )
    ax.plot(*e.true_mean, "*", color="tab:green", ms=10)
    for k, a in ((1, 0.25), (2, 0.12)):
        _circle(
            ax,
            e.pred_mean,
            k * e.pred_sigma,
            color="tab:red",
            alpha=a,
            label=f"predicted {k}σ" if k == 1 else f"predicted {k}σ",
        )
    ax.plot(*e.pred_mean, "x", color="tab:red", ms=8, mew=2)
    ax.plot(*e.start, "o", color="k", ms=6, label="start")
    ax.arrow(
        *e.start,
        0.35 * np.cos(e.start_yaw),
        0.35 * np.sin(e.start_yaw),
        width=0.03,
        color="k",
        length_includes_head=True,
    )
    verdict = "success" if e.success else "miss"
    ax.set_title(
        f"{e.kitchen}: “{e.task}” — {verdict}, end {e.final_distance:.2f} m from truth", fontsize=9
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 0.45), fontsize=7, frameon=False)
    if e.image is not None:
        iax = fig.add_axes([0.70, 0.52, 0.27, 0.38])
        iax.imshow(e.image)
        iax.set_title("robot's view", fontsize=8)
        iax.axis("off")
    fig.savefig(path + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


def plot_obstacle(demo: dict, kitchen, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs = demo["obstacle"]
    fig = plt.figure(figsize=(9, 5.2))
    ax = fig.add_axes([0.06, 0.1, 0.62, 0.8])
    _draw_kitchen(ax, kitchen, demo["grid"])
    hull = obs.hull_world
    ax.fill(
        *hull.T, color="tab:orange", alpha=0.3, label=f"task obstacle (hull, {obs.sigma_bound:g}σ)"
    )
    for poly in getattr(obs.union_world, "geoms", [obs.union_world]):
        ax.plot(*np.asarray(poly.exterior.coords).T, color="tab:red", lw=1, label="_")
    ax.plot([], [], color="tab:red", lw=1, label="bounded regions (union)")
    ax.plot([], [], "x", color="tab:red", ms=7, mew=2, label="predicted means")
    for i, (m, s) in enumerate(demo["true"]):
        _circle(
            ax,
            m,
            success_radius(s),
            fill=False,
            ec="tab:green",
            lw=1.5,
            label="true region (success disc)" if i == 0 else "_",
        )
        ax.plot(*m, "*", color="tab:green", ms=9)
    for c, text in zip(obs.to_world(obs.centres), demo["texts"], strict=True):
        ax.plot(*c, "x", color="tab:red", ms=8, mew=2)
        ax.annotate(
            f"“{text}”", c, xytext=(4, 4), textcoords="offset points", fontsize=7, color="tab:red"
        )
    if demo["direct"] is not None:
        ax.plot(*demo["direct"].path.T, ":", color="0.3", lw=1.5, label="path ignoring it")
        ax.plot(*demo["around"].path.T, "-", color="tab:blue", lw=2, label="path avoiding it")
    s, yaw = demo["view"], demo["yaw"]
    ax.plot(*s, "o", color="k", ms=6, label="robot (view)")
    ax.arrow(
        *s, 0.35 * np.cos(yaw), 0.35 * np.sin(yaw), width=0.03, color="k", length_includes_head=True
    )
    ax.set_title(f"task obstacle for “{title}” ({kitchen.key})", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 0.45), fontsize=7, frameon=False)
    iax = fig.add_axes([0.70, 0.52, 0.27, 0.38])
    iax.imshow(demo["image"])
    iax.set_title("robot's view", fontsize=8)
    iax.axis("off")
    fig.savefig(path + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


def write_report(
    out: str, summary: dict, rows: list[dict], setup: dict, figures: list[str]
) -> None:
    files.atomic_write_text(
        os.path.join(out, "navigation.json"),
        json.dumps({"setup": setup, "summary": summary, "episodes": rows}, indent=1),
    )

    def f(v, fmt="{:.3f}"):
        return "n/a" if v is None else fmt.format(v)

    s = summary
    lines = [
        "# Task-directed navigation",
        "",
        f"Command: `{setup['command']}`",
        "",
        f"Run: `{setup['workdir']}` (step {setup['step']}); {s['episodes']} episodes in "
        f"{len(setup['kitchens'])} held-in kitchens, unseen tasks only, starts: {setup['start']}, "
        f"seed {setup['seed']}; "
        f"robot radius {setup['robot_radius']} m, camera {setup['camera_pitch']} rad down at head "
        f"height, {setup['image_size']} px views.",
        "",
        f"Success: the path ends within max(σ_true, {SUCCESS_RADIUS} m) of the true region's mean "
        "(ground plane). SPL: success weighted by shortest / max(path, shortest), with the shortest "
        "path to that disc on the same grid.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate | {f(s['success_rate'])} |",
        f"| SPL | {f(s['spl'])} |",
        f"| success within 0.5 m | {f(s['success_rate_0.5m'])} |",
        f"| goal inside the predicted 2σ region | {f(s['goal_in_region_rate'])} |",
        f"| path / shortest (successes), mean | {f(s['path_ratio_mean'])} |",
        f"| path / shortest (successes), median | {f(s['path_ratio_median'])} |",
        f"| final distance to true mean, median (m) | {f(s['final_distance_median'])} |",
        f"| predicted mean error, median (m) | {f(s['pred_error_median'])} |",
        f"| collisions | {s['collisions']} |",
        f"| smallest clearance along any path (m) | {f(s['min_clearance'])} |",
        "",
    ]
    lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures]
    files.atomic_write_text(os.path.join(out, "navigation.md"), "\n".join(lines) + "\n")


# =============================================================================
# Command line
# =============================================================================


def _synthetic_root(config) -> str:
    for field in ("synthetic", "smoke"):
        if field in config and "root" in config[field]:
            return config[field].root
    raise NavigationError(
        "the experiment names no synthetic kitchens (config.synthetic.root); navigation runs "
        "in the synthetic kitchens only; pass --root"
    )


def _held_in(config, table: dict) -> list[str]:
    keep = [k for k in str(config.data.kitchens or "").split(",") if k]
    drop = {k for k in str(config.data.exclude_kitchens or "").split(",") if k}
    return [k for k in table["kitchens"] if (not keep or k in keep) and k not in drop]


def main(argv=None) -> int:
    from slapjax import config as config_lib
    from slapjax import input_pipeline, predictor, train

    parser = argparse.ArgumentParser(
        prog="python -m slapjax navigate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_experiment_flags(parser)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="report folder (default: WORKDIR/navigation)")
    parser.add_argument("--root", default=None, help="synthetic root (default: the experiment's)")
    parser.add_argument("--plots", type=int, default=4, help="episodes to plot")
    parser.add_argument("--radius", type=float, default=ROBOT_RADIUS, help="robot radius (m)")
    parser.add_argument(
        "--start",
        choices=START_MODES,
        default="station",
        help="where episodes start: at another station's spot facing it, as "
        "the demonstrations' still frames do (default), or anywhere on the "
        "free floor with any heading",
    )
    args = parser.parse_args(argv)
    workdir = args.workdir or os.path.join("runs", args.exp)
    out = args.out or os.path.join(workdir, "navigation")
    try:
        if args.episodes < 1:
            raise NavigationError(f"--episodes must be >= 1, got {args.episodes}")
        model = predictor.SlapModel.from_workdir(workdir)
        config = model.config
        root = args.root or _synthetic_root(config)
        truth = load_kitchens(root)
        kitchens, heights = truth.kitchens, truth.heights
        table = input_pipeline.load_task_table(config.data.dir)
        held_in = set(_held_in(config, table))
        tasks = [t for t in table["tasks"] if not t["seen"] and t["kitchen"] in held_in]
        if not tasks:
            raise NavigationError(
                f"{config.data.dir}: no unseen task in a held-in kitchen ({sorted(held_in)})"
            )
        image_size = int(config.data.image_size)
        os.makedirs(out, exist_ok=True)
        episodes = run_episodes(
            model,
            kitchens,
            heights,
            tasks,
            episodes=args.episodes,
            seed=args.seed,
            image_size=image_size,
            radius=args.radius,
            keep_images=args.plots,
            start_mode=args.start,
        )
        figures, demo = [], None
        for i, e in enumerate(episodes[: args.plots]):
            p = os.path.join(out, f"episode_{i:02d}.png")
            plot_episode(
                e,
                kitchens[e.kitchen],
                grid_from_kitchen(kitchens[e.kitchen], radius=args.radius),
                p,
            )
            figures.append(p)
        # The task obstacle in the first held-in kitchen with a stove task and a sink task.
        for key in sorted(held_in):
            here = [t for t in table["tasks"] if t["kitchen"] == key]
            kinds = {truth.keysteps.get(str(t["task_id"]), {}).get("kind") for t in here}
            if key in kitchens and {k for _, k in TASK_SET} <= kinds:
                nearest = nearest_keystep_tasks(TASK_SET, here, truth.keysteps)
                demo = obstacle_demo(
                    model,
                    kitchens[key],
                    nearest,
                    image_size=image_size,
                    height=heights.get(key, CAMERA_HEIGHT),
                    radius=args.radius,
                )
                p = os.path.join(out, "task_obstacle.png")
                plot_obstacle(demo, kitchens[key], p, ", and ".join(t for t, _ in TASK_SET))
                figures.append(p)
                break
    except (NavigationError, config_lib.ConfigError, train.TrainingError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = summarize(episodes)
    setup = {
        "command": "python -m slapjax navigate "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "workdir": workdir,
        "step": model.step,
        "seed": args.seed,
        "start": args.start,
        "kitchens": sorted(held_in),
        "robot_radius": args.radius,
        "camera_pitch": CAMERA_PITCH,
        "image_size": image_size,
        "success_radius": SUCCESS_RADIUS,
        "task_obstacle": None
        if demo is None
        else {
            "task_set": [t for t, _ in TASK_SET],
            "texts": demo["texts"],
            "collision": demo["collision"],
            "path_enters_obstacle": demo["enters_obstacle"],
            "hull_world": np.round(demo["obstacle"].hull_world, 3).tolist(),
            "area_m2": round(demo["obstacle"].area, 3),
        },
    }
    write_report(out, summary, [e.summary() for e in episodes], setup, figures)
    print(json.dumps(summary, indent=2))
    print(f"report: {os.path.join(out, 'navigation.md')}")
    return 0
