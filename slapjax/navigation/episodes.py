"""Navigation episodes: the robot's view, one episode, where episodes start, their summary.

An episode: the robot renders its egocentric view (camera at head height with
a slight downward pitch, as the training frames are), the model predicts the
task's region, the goal is the reachable cell nearest the predicted mean, and
the planner finds a path to it. Success, SPL and the other metrics are
defined in `slapjax.navigation`'s docstring; `summarize` computes them.

A mixture run predicts several modes: the goal is the heaviest one with a reachable
cell (`modes.choose_goal`). A task done at several stations (`true_modes`) succeeds at
any of them (`modes`' docstring).

A run with a heading (`facing.has_heading`) ends turned to its predicted heading of the goal
(`facing.goal_heading`); with the task table's headings, each episode then records that
heading, the direction of the path's last step (what a robot without a heading faces), the
true heading at the place reached and whether each is within 30 degrees (`facing`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tqdm import tqdm

from slapjax import fusion, geometry, obstacles
from slapjax.navigation import facing, modes
from slapjax.navigation.grid import ROBOT_RADIUS, NavigationError, grid_from_kitchen
from slapjax.navigation.planner import Planner, PlanResult, collides, path_clearance
from slapjax.sim import ground_truth, motion
from slapjax.sim.render import render_view

CAMERA_HEIGHT = ground_truth.DEFAULT_HEAD_HEIGHT  # m; when the ground truth has no head height
CAMERA_PITCH = 0.35  # rad down: what the synthetic person's head does while still between stations
SUCCESS_RADIUS = 0.3  # m
MIN_START_DISTANCE = 1.0  # m from the true region's mean, so no episode starts at the goal
START_MODES = ("station", "free")


def robot_camera(xy, yaw: float, height: float = CAMERA_HEIGHT, pitch: float = CAMERA_PITCH):
    """T_world_rgb [4, 4] of the robot's upright camera (x right, y down, z forward)."""
    T = np.eye(4)
    T[:3, :3] = motion.camera_rotation(yaw, pitch, 0.0)
    T[:3, 3] = [xy[0], xy[1], height]
    return T


def look_around_cameras(xy, yaw: float, n: int, height: float = CAMERA_HEIGHT) -> np.ndarray:
    """T_world_rgb [n, 4, 4] of a robot turning on the spot: headings yaw + 2 pi i / n."""
    return np.stack([robot_camera(xy, yaw + 2 * np.pi * i / n, height) for i in range(n)])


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
    # A mixture run's modes (weights [K], means [K, 2] world, sigmas [K]) and the one it
    # went to; None for a unimodal run (pred_mean and pred_sigma are its one region).
    pred_modes: tuple | None = None
    goal_mode: int | None = None
    # A multi-station task: its stations and their true centres [M, 2] (None: one station,
    # the task table's region true_mean / true_sigma).
    true_stations: tuple | None = None
    true_modes: np.ndarray | None = None
    look_around: int = 1  # views fused before planning (1: the start's view alone)
    fusion_rule: str = "product"  # which views entered the fusion (`fusion.RULES`)
    # A run with a heading, on a task table with headings (`facing`): its world heading of the
    # goal (mean, kappa), the arrival direction of the path, and the true heading where the
    # path ends (None: no heading, or the path was not reachable).
    pred_heading: tuple | None = None
    path_yaw: float | None = None
    true_heading: float | None = None

    def heading_errors(self) -> tuple[float, float] | None:
        """(predicted, path-direction) heading error at the end (rad), or None."""
        if self.pred_heading is None or self.true_heading is None or self.path_yaw is None:
            return None
        return (
            facing.error(self.pred_heading[0], self.true_heading),
            facing.error(self.path_yaw, self.true_heading),
        )

    def pred_error(self) -> float:
        """Distance from the predicted mean navigated to, to the (nearest) true centre."""
        if self.true_modes is None:
            return float(np.linalg.norm(self.pred_mean - self.true_mean))
        return float(np.min(np.linalg.norm(self.true_modes - self.pred_mean, axis=-1)))

    def summary(self) -> dict:
        """The episode's row of navigation.json (mode keys only for mixtures / multi-station)."""
        p = self.plan.length if self.plan.reachable else None
        row = {
            "kitchen": self.kitchen,
            "task_index": self.task_index,
            "task": self.task,
            "start": np.round(self.start, 3).tolist(),
            "start_yaw": round(self.start_yaw, 4),
            "true_mean": np.round(self.true_mean, 3).tolist(),
            "true_sigma": round(self.true_sigma, 4),
            "pred_mean": np.round(self.pred_mean, 3).tolist(),
            "pred_sigma": round(self.pred_sigma, 4),
            "pred_error": round(self.pred_error(), 4),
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
        if self.pred_modes is not None:
            w, m, sg = self.pred_modes
            row["pred_modes"] = [
                {
                    "weight": round(float(a), 4),
                    "mean": np.round(b, 3).tolist(),
                    "sigma": round(float(c), 4),
                }
                for a, b, c in zip(w, m, sg, strict=True)
            ]
            row["goal_mode"] = self.goal_mode
        if self.look_around > 1:
            row["look_around"] = self.look_around
            if self.fusion_rule != "product":
                row["fusion"] = self.fusion_rule
        if self.true_modes is not None:
            row["true_stations"] = list(self.true_stations)
            row["true_modes"] = np.round(self.true_modes, 3).tolist()
        errors = self.heading_errors()
        if errors is not None:
            tol = facing.HEADING_TOLERANCE
            row["heading"] = {
                "pred_mean": round(self.pred_heading[0], 4),
                "pred_kappa": round(self.pred_heading[1], 4),
                "true": round(self.true_heading, 4),
                "error_deg": round(float(np.degrees(errors[0])), 2),
                "success": bool(self.success and errors[0] <= tol),
                "path_yaw": round(self.path_yaw, 4),
                "path_error_deg": round(float(np.degrees(errors[1])), 2),
                "path_success": bool(self.success and errors[1] <= tol),
            }
        return row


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
    true_modes=None,
    min_weight: float = modes.MIN_WEIGHT,
    look_around: int = 1,
    fusion_rule: str = "product",
    familiarity=None,
    task_row: dict | None = None,
) -> Episode:
    """One episode: view(s) -> predicted region(s) -> goal -> path -> checks.

    `render(kitchen, T_world_rgb, image_size) -> uint8 [S, S, 3]` defaults to the
    synthetic renderer; `model` is anything with `predict(images, texts)` (and with
    `modes` > 1, `predict_modes`). true_modes: a multi-station task's [(station, centre
    [2])] (two or more); the episode then succeeds at any of them. look_around: N views at
    equal headings from the start (`look_around_cameras`; the first is the start's), their
    predictions fused in the world frame (`slapjax.fusion`: K = 1 the product of the
    Gaussians, K > 1 every view's modes merged); 1 is one view, exactly as before.
    fusion_rule: which of the N views enter the fusion (`fusion.RULES`; "product": all);
    "familiar" needs `familiarity(images [N, S, S, 3]) -> [N]` (`familiar.Familiarity`).
    task_row: the task-table row (its `heading` and modes' headings: the truth a run with a
    heading is measured against, `facing.true_heading`).
    """
    render = render_view if render is None else render
    if look_around < 1:
        raise NavigationError(f"look_around must be >= 1, got {look_around}")
    if look_around == 1:
        T = robot_camera(start_xy, start_yaw, camera_height)
        image = render(kitchen, T, image_size)
        origin, yaw = geometry.ego_frame(T)
        weights, mu, sigma = modes.predicted_modes(model, image, [task])
        means = np.stack(
            [geometry.ego_to_world(np.asarray(m, np.float64), origin, yaw)[:2] for m in mu[0]]
        )
        images, view_yaws, view_means = image[None], np.array([yaw]), means[None]
    else:
        # N views at equal headings from the start, fused in the world frame.
        poses = look_around_cameras(start_xy, start_yaw, look_around, camera_height)
        views = np.stack([render(kitchen, T, image_size) for T in poses])
        image = views[0]
        confidence = None
        if fusion_rule == "familiar":
            if familiarity is None:
                raise NavigationError("--fusion familiar needs a familiarity score per view")
            confidence = familiarity(views)
        per_view = modes.predicted_views(model, views, [task])
        weights, mu, sigma = fusion.fuse(*per_view, poses, rule=fusion_rule, confidence=confidence)
        means = np.asarray(mu[0, :, :2], np.float64)
        origins, view_yaws = fusion.ego_poses(poses)
        view_means = geometry.ego_to_world(
            np.asarray(per_view[1][:, 0], np.float64), origins[:, None], view_yaws[:, None]
        )[..., :2]
        images = views
    true_mean = np.asarray(true_mean, np.float64)[:2]

    # The goal: the reachable cell nearest the predicted mean (inside the region when one is)
    # of the heaviest mode with a reachable cell (`modes.GOAL_RULE`).
    found = modes.choose_goal(planner, start_xy, means, weights[0], min_weight)
    k_goal = int(np.argmax(weights[0])) if found is None else found[0]
    pred_mean, pred_sigma = means[k_goal], float(sigma[0, k_goal])
    if found is None:
        plan = PlanResult(False, planner.start_problem(start_xy) or "no reachable cell")
        goal_in_region = False
    else:
        _, goal, d_goal = found
        goal_in_region = d_goal <= sigma_bound * pred_sigma
        plan = planner.plan(start_xy, goal)

    # The truth: the task table's region, or each true station's disc.
    if true_modes is None:
        targets = [(true_mean, success_radius(true_sigma))]
    else:
        targets = [(np.asarray(c, np.float64)[:2], SUCCESS_RADIUS) for _, c in true_modes]
    lengths = [planner.shortest_to_disc(start_xy, c, r) for c, r in targets]
    nearest = int(np.argmin(lengths))
    shortest = lengths[nearest]
    centre, r_succ = targets[nearest]
    best = planner.nearest_reachable(start_xy, centre, within=r_succ)
    shortest_path = None
    if best is not None:
        # The cell of the disc nearest in path length, not in straight line.
        dist = planner.distances_from(start_xy)
        d = np.linalg.norm(planner.grid.centres() - centre, axis=-1)
        k = np.unravel_index(int(np.argmin(np.where(d <= r_succ, dist, np.inf))), d.shape)
        shortest_path = planner.plan(start_xy, planner.grid.centre(k)).path

    if plan.reachable:
        ends = [float(np.linalg.norm(plan.path[-1] - c)) for c, _ in targets]
        final = min(ends)
        success = any(e <= r for e, (_, r) in zip(ends, targets, strict=True))
        collision = collides(plan.path, planner.grid)
        clearance = path_clearance(plan.path, planner.grid)
    else:
        final, collision, clearance, success = float("inf"), False, float("nan"), False

    # Which way it faces at the end: its predicted heading of the goal (a run with one).
    pred_heading = path_yaw = true_heading = None
    if facing.has_heading(model) and plan.reachable:
        mean_h, kappa_h = facing.view_headings(model, images, [task])
        pred_heading = facing.goal_heading(
            mean_h[:, 0], kappa_h[:, 0], view_yaws, view_means, pred_mean
        )
        path_yaw = facing.arrival_yaw(plan.path, start_yaw)
        true_heading = None if task_row is None else facing.true_heading(task_row, plan.path[-1])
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
        success=bool(success),
        collision=bool(collision),
        clearance=clearance,
        image=np.asarray(image) if keep_image else None,
        pred_modes=None if modes.num_modes(model) == 1 else (weights[0], means, sigma[0]),
        goal_mode=None if modes.num_modes(model) == 1 else k_goal,
        look_around=int(look_around),
        fusion_rule=fusion_rule if look_around > 1 else "product",
        true_stations=None if true_modes is None else tuple(n for n, _ in true_modes),
        true_modes=None if true_modes is None else np.stack([t[0] for t in targets]),
        pred_heading=pred_heading,
        path_yaw=path_yaw,
        true_heading=true_heading,
    )


def _far_from(xy, targets) -> bool:
    """Whether `xy` is at least MIN_START_DISTANCE from every target [M, 2|3] (or one [2|3])."""
    targets = np.asarray(targets, np.float64)
    rows = targets[None] if targets.ndim == 1 else targets
    return all(np.linalg.norm(xy - t[:2]) >= MIN_START_DISTANCE for t in rows)


def _connected(planner: Planner, xy, targets, r_succ: float) -> bool:
    """Whether some target's success disc is reachable from `xy`."""
    targets = np.asarray(targets, np.float64)
    rows = targets[None] if targets.ndim == 1 else targets
    return any(np.isfinite(planner.shortest_to_disc(xy, t, r_succ)) for t in rows)


def sample_start(planner: Planner, true_mean, r_succ: float, rng, tries: int = 200):
    """A random passable cell centre connected to the true region and away from it, and a yaw.

    true_mean: one centre [2|3], or a multi-station task's centres [M, 2|3] (away from all,
    connected to one).
    """
    ok = np.argwhere(planner.grid.passable)
    if len(ok) == 0:
        return None
    for _ in range(tries):
        cell = tuple(ok[int(rng.integers(len(ok)))])
        xy = planner.grid.centre(cell)
        if not _far_from(xy, true_mean):
            continue
        if _connected(planner, xy, true_mean, r_succ):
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
    true_mean: as `sample_start`'s.
    """
    names = list(kitchen.stations)
    for i in rng.permutation(len(names)):
        station = kitchen.stations[names[int(i)]]
        xy = np.asarray(station.stand, np.float64)[:2] + rng.uniform(-jitter, jitter, 2)
        if not _far_from(xy, true_mean):
            continue
        found = planner.nearest_reachable(xy, xy, within=0.2)
        if found is None:
            continue
        xy = np.asarray(found[0], np.float64)
        if _connected(planner, xy, true_mean, r_succ):
            return xy, station.facing_yaw() + float(rng.uniform(-yaw_jitter, yaw_jitter))
    return None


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
    true_modes: dict | None = None,
    min_weight: float = modes.MIN_WEIGHT,
    look_around: int = 1,
    fusion_rule: str = "product",
    familiarity=None,
) -> list[Episode]:
    """`episodes` episodes over (kitchen, task) drawn at random from `tasks` (task-table rows).

    `start_mode`: "station" starts at another station's standing spot facing it
    (`sample_station_start`), "free" anywhere on the free floor with any heading.
    true_modes: {task index: [(station, centre [2])]} (`modes.true_stations`); a task with
    two or more is a multi-station task (its starts keep away from all of its stations).
    look_around: views per episode and fusion_rule the views they fuse (`run_episode`).
    The episodes (tasks, starts) depend on the seed and the tasks only, not on the model
    nor on look_around: the same seed gives the same episodes.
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
        stations = (true_modes or {}).get(t["index"])
        stations = stations if stations is not None and len(stations) > 1 else None
        if stations is None:
            r_succ, targets = success_radius(t["sigma"]), t["mean"]
        else:
            r_succ, targets = SUCCESS_RADIUS, np.stack([c for _, c in stations])
        if start_mode == "station":
            start = sample_station_start(planner, kitchen, targets, r_succ, rng)
        else:
            start = sample_start(planner, targets, r_succ, rng)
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
                true_modes=stations,
                min_weight=min_weight,
                look_around=look_around,
                fusion_rule=fusion_rule,
                familiarity=familiarity,
                task_row=t,
            )
        )
        bar.update(1)
    bar.close()
    return out


def summarize(episodes: list[Episode]) -> dict:
    """The metrics of navigation.json's "summary" over the episodes."""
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
        **_heading_summary(rows),
    }


def _heading_summary(rows: list[dict]) -> dict:
    """The heading metrics (`facing`), for a run with a heading on a task table with headings:
    success with the heading within 30 degrees (over every episode, as success_rate), its
    ratio to position success, the same for the path's arrival direction, and the median
    errors (degrees) over the position successes. Empty for any other run."""
    if not any("heading" in r for r in rows):
        return {}
    n = len(rows)
    ok = [r["heading"] for r in rows if r["success"] and "heading" in r]
    rate = sum(h["success"] for h in ok) / n
    success = sum(r["success"] for r in rows) / n
    return {
        "heading_success_rate": rate,
        "heading_success_ratio": rate / success if success else None,
        "path_heading_success_rate": sum(h["path_success"] for h in ok) / n,
        "heading_error_median_deg": float(np.median([h["error_deg"] for h in ok])) if ok else None,
        "path_heading_error_median_deg": (
            float(np.median([h["path_error_deg"] for h in ok])) if ok else None
        ),
    }
