"""The paper's task obstacle in a synthetic kitchen, and a path that goes around it.

The paper's task set ("preheat the oil", "wash the dishes") is matched by
keywords to the kitchen's keysteps of the right station kind; the model
predicts their regions from one robot view, `slapjax.obstacles` bounds them
into a task obstacle, and the planner routes around it as a region to avoid.
A mixture run's obstacle bounds every mode of every task (`slapjax.obstacles`).
"""

from __future__ import annotations

import numpy as np
import shapely

from slapjax import geometry, obstacles
from slapjax.navigation import modes
from slapjax.navigation.episodes import robot_camera
from slapjax.navigation.grid import ROBOT_RADIUS, NavigationError, grid_from_kitchen
from slapjax.navigation.planner import Planner, collides
from slapjax.sim.render import render_view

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


def _kind(task: dict, keysteps: dict):
    return keysteps.get(str(task["task_id"]), {}).get("kind")


def nearest_keystep_tasks(task_set, tasks_here: list[dict], keysteps: dict) -> list[dict]:
    """For each (text, station kind): the kitchen's task of that kind sharing most words with it.

    The synthetic keysteps don't include the paper's strings verbatim ("preheat the
    oil" is closest to "Heat oil in the skillet on the stove"), so the task obstacle
    is built from these, and their regions are the truth it is drawn against.
    """
    out = []
    for text, kind in task_set:
        here = [t for t in tasks_here if _kind(t, keysteps) == kind]
        if not here:
            raise NavigationError(f"no {kind} task in kitchen {tasks_here[0]['kitchen']!r}")
        out.append(
            max(here, key=lambda t, text=text: (_overlap(text, t["description"]), -t["index"]))
        )
    return out


def demo_tasks(kitchens, tasks: list[dict], keysteps: dict, task_set=TASK_SET):
    """(kitchen key, its `nearest_keystep_tasks`) for the first of `kitchens` that has a task of
    every station kind of the task set, or None when none has."""
    needed = {kind for _, kind in task_set}
    for key in kitchens:
        here = [t for t in tasks if t["kitchen"] == key]
        if needed <= {_kind(t, keysteps) for t in here}:
            return key, nearest_keystep_tasks(task_set, here, keysteps)
    return None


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
    true_modes=None,
) -> dict:
    """A task obstacle from a robot view in `kitchen`, and a path that goes around it.

    nearest: task-table rows of the task set (see `nearest_keystep_tasks`); the model
    is given `texts` (default: their descriptions). The view: from the kitchen's
    open-floor start cell, facing the midpoint of the tasks' true regions. The path:
    among random goals, the one whose direct path crosses the obstacle most, planned
    again with the obstacle as a region to avoid (from the nearest cell outside it
    when the robot stands inside it). true_modes: per task of `nearest`, its true
    stations' centres [M, 2] when it is a multi-station task, else None (drawn instead of
    the task table's region).
    """
    render = render_view if render is None else render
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
        crossing = _line(direct.path).intersection(obstacle.polygon_world).length
        if best is None or crossing > best[0]:
            best = (crossing, direct, around)
    if best is not None and best[0] <= 0:
        best = None  # no path crosses it: nothing to go around
    out = {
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
        else bool(_line(best[2].path).intersects(obstacle.polygon_world)),
    }
    if modes.num_modes(model) > 1:
        out["modes"] = modes.num_modes(model)
    if true_modes is not None and any(m is not None for m in true_modes):
        out["true_modes"] = [None if m is None else np.asarray(m, np.float64) for m in true_modes]
    return out


def _line(path):
    """A planned path as a shapely geometry: a path of one point (the goal is the start's
    cell) is a Point, which shapely's LineString refuses."""
    path = np.asarray(path, np.float64).reshape(-1, 2)
    return shapely.Point(path[0]) if len(path) == 1 else shapely.LineString(path)


def demo_summary(demo: dict, task_set=TASK_SET) -> dict:
    """The demo's entry in navigation.json (setup.task_obstacle); a mixture's also names its
    regions' tasks and weights."""
    out = {
        "task_set": [t for t, _ in task_set],
        "texts": demo["texts"],
        "collision": demo["collision"],
        "path_enters_obstacle": demo["enters_obstacle"],
        "hull_world": np.round(demo["obstacle"].hull_world, 3).tolist(),
        "area_m2": round(demo["obstacle"].area, 3),
    }
    if demo.get("modes", 1) > 1:
        obs = demo["obstacle"]
        out["modes"] = demo["modes"]
        out["regions"] = [
            {"task": int(t), "weight": round(float(w), 4), "radius": round(float(r), 4)}
            for t, w, r in zip(obs.tasks, obs.weights, obs.radii, strict=True)
        ]
    return out
