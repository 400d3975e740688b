"""The service's answers: task regions and task obstacles, as JSON, in one stated frame.

A region is `{"task", "mean": [x, y, z], "sigma"}` in the image's egocentric frame (`FRAME`).
An export whose head.json declares `"modes": K` with K > 1 (mixture regions) also gives each
region `"modes": [{"weight", "mean", "sigma"}, ...]`, heaviest first (ties in the head's
order); its `mean` and `sigma` are then the mixture's moment-matched single region, as the
data's single-Gaussian fields are. Exports with one mode (every export before mixtures)
answer without `modes`, exactly as before. The predictor's `predict_each` gives, per image,
(mean [T, 3], sigma [T]) for one mode and (weight [T, K], mean [T, K, 3], sigma [T, K]) for
K; `regions` and `task_obstacle` take either.

An export with a heading (head.json `"heading"`, `SlapPredictor.heading`) gives each region
`"heading": {"mean", "kappa"}` (the yaw to face in the image's egocentric frame, radians, and
the von Mises concentration), and each of a mixture's modes its own; the region's is its
heaviest mode's. The predictor's outputs then end with heading [T, 2] ([T, K, 2]) of (mean,
kappa), which `regions(..., heading=True)` splits off. Exports without one answer as before.

A task obstacle is Algorithm 1 (`slapjax.obstacles`, pure numpy/scipy/shapely): the convex
hull of every region's disc of radius sigma_bound * sigma (for a mixture, of every mode's but
those lighter than `obstacles.MODE_MIN_WEIGHT`; each task keeps its heaviest).
"""

from __future__ import annotations

import numpy as np

from slapjax import obstacles

FRAME = "egocentric: origin at the camera, x forward, y left, z up; metres"


def moment_match(weight, mean, sigma) -> tuple[np.ndarray, float]:
    """One isotropic region with a mixture's mean and ground-plane spread.

    weight [K], mean [K, 3], sigma [K] -> mean [3], sigma: the total ground-plane covariance
    sum_k w_k (sigma_k^2 I + d_k d_k^T), d_k the offset of mode k, is matched by its
    average variance per axis (half the trace). `torch_predictor.moment_match` (which a
    service vendors without this file) and `slapjax.regions.mixture_moments` are the same rule.
    """
    w = np.asarray(weight, np.float64)
    w = w / w.sum()
    mu = np.asarray(mean, np.float64)
    s = np.asarray(sigma, np.float64)
    centre = w @ mu
    offset = mu[:, :2] - centre[:2]
    variance = w @ (s**2 + 0.5 * np.sum(offset**2, axis=-1))
    return centre, float(np.sqrt(variance))


def _heading(h) -> dict:
    return {"mean": float(h[0]), "kappa": float(h[1])}


def regions(tasks: list[str], output: tuple, heading: bool = False) -> list[dict]:
    """The `regions` list of one image's answer, in the order of `tasks`; `heading`: the
    output's last element is the heading (see the module docstring)."""
    headings = np.asarray(output[-1]) if heading else None
    output = output[:-1] if heading else output
    if len(output) == 2:
        mean, sigma = (np.asarray(a) for a in output)
        out = [
            {"task": task, "mean": [float(v) for v in m], "sigma": float(s)}
            for task, m, s in zip(tasks, mean, sigma, strict=True)
        ]
        if heading:
            for region, h in zip(out, headings, strict=True):
                region["heading"] = _heading(h)
        return out
    weight, mean, sigma = (np.asarray(a) for a in output)
    out = []
    for i, (task, w, m, s) in enumerate(zip(tasks, weight, mean, sigma, strict=True)):
        centre, spread = moment_match(w, m, s)
        order = np.argsort(-w, kind="stable")  # heaviest first, ties in the head's order
        modes = [
            {"weight": float(w[k]), "mean": [float(v) for v in m[k]], "sigma": float(s[k])}
            | ({"heading": _heading(headings[i, k])} if heading else {})
            for k in order
            if w[k] > 0
        ]
        region = {"task": task, "mean": [float(v) for v in centre], "sigma": spread}
        if heading:
            region["heading"] = _heading(headings[i, order[0]])
        out.append({**region, "modes": modes})
    return out


def task_obstacle(
    tasks: list[str], output: tuple, sigma_bound: float, heading: bool = False
) -> dict:
    """The `/v1/task-obstacle` answer: hull vertices (counter-clockwise), area, regions.

    A mixture's obstacle is `slapjax.obstacles`' over its modes (those of weight at least
    `obstacles.MODE_MIN_WEIGHT`, and each task's heaviest), as the JAX side computes it.
    `heading`: as `regions`' (the obstacle is the regions' alone).
    """
    regions_out = regions(tasks, output, heading)
    output = output[:-1] if heading else output
    if len(output) == 2:
        mean, sigma = (np.asarray(a, np.float64) for a in output)
        obstacle = obstacles.task_obstacle(mean, sigma, sigma_bound=sigma_bound)
    else:
        weight, mean, sigma = (np.asarray(a, np.float64) for a in output)
        obstacle = obstacles.task_obstacle(mean, sigma, sigma_bound=sigma_bound, weights=weight)
    return {
        "frame": FRAME,
        "sigma_bound": sigma_bound,
        "polygon": [[float(x), float(y)] for x, y in obstacle.hull],
        "area": obstacle.area,
        "regions": regions_out,
    }
