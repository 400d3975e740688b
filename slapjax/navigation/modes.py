"""Mixture regions in navigation: predicted modes, the goal among them, true stations, the
comparison of a unimodal run with a mixture run.

  * Predicted modes (`predicted_modes`): a run with `modes` = K > 1 answers with its K
    modes (`predict_modes`); any other model (K = 1) with its one region from `predict`,
    as a mode of weight 1, so a unimodal run navigates exactly as it always did.
  * The goal (`choose_goal`, rule GOAL_RULE): the heaviest mode that has a reachable cell
    (the reachable cell nearest the mode's mean, as a unimodal goal is). The rule before,
    "nearest": among the modes with weight >= MIN_WEIGHT (0.2), the one nearest by path
    length from the robot's start (the heaviest reachable one when none is that heavy).
    From a robot's view the lighter modes are the wrong ones more often than the heaviest:
    on the demo's 100 multi-station episodes from station starts, going to the heaviest
    mode ends at a station in 26, the nearest heavy one in 10 (issue 26; README). For one
    mode: the reachable cell nearest its mean, either way.
  * True stations (`true_stations`): the stations a task's take did it at, from the
    synthetic kitchens' ground truth (`takes[take].modes[str(step id)]`, else the
    stations of the take's segments of that step); each station's true region is where
    the person stood there for that step (the mean of `takes[take].stands` spots during
    those segments, else the station's standing spot). A task with more than one is a
    multi-station task: an episode on it succeeds when the path ends within
    `SUCCESS_RADIUS` of any of them. Single-station tasks keep the task table's region.
  * `compare`: success and SPL of both runs on the same episodes, split into
    multi-station and single-station tasks, with the paired counts and McNemar's exact
    test (navigation.json's `modes`).
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from slapjax.navigation.grid import NavigationError
from slapjax.navigation.planner import Planner

MIN_WEIGHT = 0.2  # "nearest": a lighter mode is not a goal (unless no heavier one is reachable)
GOAL_RULES = ("heaviest", "nearest")
GOAL_RULE = "heaviest"  # choose_goal's default (module docstring)


def num_modes(model) -> int:
    """K of a model: its `modes` (a `slapjax.run.Run`), 1 for one without."""
    return int(getattr(model, "modes", 1))


def predicted_modes(model, image, texts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weights [T, K], mu [T, K, 3] ego, sigma [T, K]) of `texts` seen in one image [H, W, 3].

    K = 1 (no `modes`, or `modes` = 1): `predict`'s region as one mode of weight 1.
    """
    images = np.asarray(image)[None]
    if num_modes(model) > 1:
        w, mu, sigma = model.predict_modes(images, list(texts))
        return np.asarray(w)[0], np.asarray(mu)[0], np.asarray(sigma)[0]
    mu, sigma = model.predict(images, list(texts))
    mu, sigma = np.asarray(mu)[0], np.asarray(sigma)[0]
    return np.ones(sigma.shape + (1,), np.float32), mu[:, None], sigma[:, None]


def predicted_views(model, images, texts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weights [N, T, K], mu [N, T, K, 3] ego, sigma [N, T, K]) of `texts` in N images
    [N, H, W, 3], one batch; `predicted_modes` for each view (K = 1: weight 1)."""
    images = np.asarray(images)
    if num_modes(model) > 1:
        return tuple(np.asarray(x) for x in model.predict_modes(images, list(texts)))
    mu, sigma = (np.asarray(x) for x in model.predict(images, list(texts)))
    return np.ones(sigma.shape + (1,), np.float32), mu[:, :, None], sigma[:, :, None]


def choose_goal(
    planner: Planner,
    start_xy,
    means_xy,
    weights,
    min_weight: float = MIN_WEIGHT,
    rule: str = GOAL_RULE,
):
    """(mode index, goal cell centre [2], its distance to the mode's mean) or None.

    means_xy [K, 2] world, weights [K]; `rule` one of GOAL_RULES (the module docstring;
    `min_weight` is the "nearest" rule's). None: no cell is reachable from the start.
    """
    if rule not in GOAL_RULES:
        raise ValueError(f"goal rule must be one of {', '.join(GOAL_RULES)}, got {rule!r}")
    means_xy = np.asarray(means_xy, np.float64).reshape(-1, 2)
    weights = np.asarray(weights, np.float64).reshape(-1)
    if len(means_xy) != len(weights) or len(weights) == 0:
        raise ValueError(f"{len(means_xy)} mode means and {len(weights)} weights")
    if len(weights) == 1:
        found = planner.nearest_reachable(start_xy, means_xy[0])
        return None if found is None else (0, found[0], found[1])
    dist = planner.distances_from(start_xy)
    found = []
    for k in range(len(weights)):
        hit = planner.nearest_reachable(start_xy, means_xy[k])
        if hit is not None:
            found.append((k, hit[0], hit[1], float(dist[planner.grid.cell(hit[0])])))
    if not found:
        return None
    if rule == "heaviest":
        k, goal, d, _ = max(found, key=lambda f: (weights[f[0]], -f[0]))
        return k, goal, d
    heavy = [f for f in found if weights[f[0]] >= min_weight]
    if heavy:
        k, goal, d, _ = min(heavy, key=lambda f: (f[3], -weights[f[0]], f[0]))
    else:
        k, goal, d, _ = max(found, key=lambda f: (weights[f[0]], -f[0]))
    return k, goal, d


def true_stations(raw: dict, kitchens: dict, task: dict) -> list[tuple[str, np.ndarray]]:
    """[(station name, true region centre [2] world)] of a task-table row (module docstring).

    raw: the ground truth's JSON; kitchens: its `world.Kitchen`s. [] when the ground truth
    has no take of that name (the task table's region is then the only truth).
    """
    take = (
        raw.get("kitchens", {}).get(task["kitchen"], {}).get("takes", {}).get(task.get("take_name"))
    )
    if take is None:
        return []
    step = str(task["task_id"])
    segments = [s for s in take.get("segments", []) if str(s.get("step_unique_id")) == step]
    names = take.get("modes", {}).get(step)
    if names is None:
        names = [s["station"] for s in segments if s.get("station")]
    names = list(dict.fromkeys(names))  # distinct, in order
    kitchen = kitchens[task["kitchen"]]
    out = []
    for name in names:
        spans = [(s["start"], s["end"]) for s in segments if s.get("station") == name]
        spots = [
            st["spot"][:2]
            for st in take.get("stands", [])
            if st.get("station") == name
            and any(st["start"] <= e and st["end"] >= s for s, e in spans)
        ]
        if spots:
            out.append((name, np.mean(np.asarray(spots, np.float64), axis=0)))
        elif name in kitchen.stations:
            out.append((name, np.asarray(kitchen.stations[name].stand, np.float64)[:2]))
        else:
            raise NavigationError(
                f"ground truth: take {task.get('take_name')!r} did step {step} at station "
                f"{name!r}, which kitchen {task['kitchen']!r} does not have"
            )
    return out


def _cell(episodes) -> dict:
    n = len(episodes)
    return {
        "n": n,
        "success": float(np.mean([e.success for e in episodes])) if n else None,
        "spl": float(np.mean([e.summary()["spl"] for e in episodes])) if n else None,
    }


def paired(a, b, names=("unimodal", "mixture")) -> dict:
    """Success of the same episodes under two settings a and b: how many both, only one
    (keys "NAME_only", `names` naming a and b) or neither got right, and McNemar's exact p."""
    if len(a) != len(b):
        raise ValueError(f"{len(a)} and {len(b)} episodes: not the same episodes")
    both = sum(x.success and y.success for x, y in zip(a, b, strict=True))
    only_a = sum(x.success and not y.success for x, y in zip(a, b, strict=True))
    only_b = sum(y.success and not x.success for x, y in zip(a, b, strict=True))
    p = stats.binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
    return {
        "both": int(both),
        f"{names[0]}_only": int(only_a),
        f"{names[1]}_only": int(only_b),
        "neither": int(len(a) - both - only_a - only_b),
        "mcnemar_p": float(p),
    }


def compare(unimodal: list, mixture: list | None, info: dict) -> dict:
    """navigation.json's `modes`: both runs on the same episodes, by kind of task.

    info: {"unimodal": {...}, "mixture": {...}} (workdir, modes of each run), merged in.
    """
    if mixture is not None and len(mixture) != len(unimodal):
        raise ValueError(f"{len(unimodal)} unimodal episodes but {len(mixture)} mixture ones")
    out = {"goal_rule": GOAL_RULE, "min_weight": MIN_WEIGHT, "runs": info}
    for kind, multi in (("multi_station", True), ("single_station", False)):
        idx = [i for i, e in enumerate(unimodal) if (e.true_modes is not None) == multi]
        a = [unimodal[i] for i in idx]
        cell = {"unimodal": _cell(a)}
        if mixture is not None:
            b = [mixture[i] for i in idx]
            cell["mixture"] = _cell(b)
            cell["paired"] = paired(a, b)
        out[kind] = cell
    return out
