"""The service's answers: task regions and task obstacles, as JSON, in one stated frame.

A region is `{"task", "mean": [x, y, z], "sigma"}` in the image's egocentric frame (`FRAME`).
An export whose head.json declares `"modes": K` with K > 1 (mixture regions) also gives each
region `"modes": [{"weight", "mean", "sigma"}, ...]`; its `mean` and `sigma` are then the
mixture's moment-matched single region, as the data's single-Gaussian fields are. Today's
exports have one mode and answer without `modes`; a K-mode predictor slots in by returning,
per image, (weight [T, K], mean [T, K, 3], sigma [T, K]) instead of (mean [T, 3], sigma [T]).

A task obstacle is Algorithm 1 (`slapjax.obstacles`, pure numpy/scipy/shapely): the convex
hull of every region's disc of radius sigma_bound * sigma (of every mode's, for a mixture).
"""

from __future__ import annotations

import numpy as np

from slapjax import obstacles

FRAME = "egocentric: origin at the camera, x forward, y left, z up; metres"


def head_modes(head_spec: dict) -> int:
    """K, the number of mixture modes head.json declares (1 when it declares none)."""
    modes = head_spec.get("modes", 1)
    if isinstance(modes, dict):  # {"count": K, ...}
        modes = modes.get("count", 1)
    if isinstance(modes, bool) or not isinstance(modes, int) or modes < 1:
        raise ValueError(f"head.json: 'modes' must be a positive integer, got {modes!r}")
    return modes


def moment_match(weight, mean, sigma) -> tuple[np.ndarray, float]:
    """One isotropic region with a mixture's mean and ground-plane spread.

    weight [K], mean [K, 3], sigma [K] -> mean [3], sigma: the total ground-plane covariance
    sum_k w_k (sigma_k^2 I + d_k d_k^T), d_k the offset of mode k, is matched by its
    average variance per axis (half the trace).
    """
    w = np.asarray(weight, np.float64)
    w = w / w.sum()
    mu = np.asarray(mean, np.float64)
    s = np.asarray(sigma, np.float64)
    centre = w @ mu
    offset = mu[:, :2] - centre[:2]
    variance = w @ (s**2 + 0.5 * np.sum(offset**2, axis=-1))
    return centre, float(np.sqrt(variance))


def regions(tasks: list[str], output: tuple) -> list[dict]:
    """The `regions` list of one image's answer, in the order of `tasks`."""
    if len(output) == 2:
        mean, sigma = (np.asarray(a) for a in output)
        return [
            {"task": task, "mean": [float(v) for v in m], "sigma": float(s)}
            for task, m, s in zip(tasks, mean, sigma, strict=True)
        ]
    weight, mean, sigma = (np.asarray(a) for a in output)
    out = []
    for task, w, m, s in zip(tasks, weight, mean, sigma, strict=True):
        centre, spread = moment_match(w, m, s)
        modes = [
            {"weight": float(wk), "mean": [float(v) for v in mk], "sigma": float(sk)}
            for wk, mk, sk in zip(w, m, s, strict=True)
            if wk > 0
        ]
        out.append(
            {"task": task, "mean": [float(v) for v in centre], "sigma": spread, "modes": modes}
        )
    return out


def discs(output: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Every disc Algorithm 1 bounds: centres [N, 3] and sigmas [N] (each weighted mode)."""
    if len(output) == 2:
        mean, sigma = output
        return np.asarray(mean, np.float64), np.asarray(sigma, np.float64)
    weight, mean, sigma = (np.asarray(a) for a in output)
    keep = weight > 0
    return mean[keep].astype(np.float64), sigma[keep].astype(np.float64)


def task_obstacle(tasks: list[str], output: tuple, sigma_bound: float) -> dict:
    """The `/v1/task-obstacle` answer: hull vertices (counter-clockwise), area, regions."""
    centres, sigmas = discs(output)
    obstacle = obstacles.task_obstacle(centres, sigmas, sigma_bound=sigma_bound)
    return {
        "frame": FRAME,
        "sigma_bound": sigma_bound,
        "polygon": [[float(x), float(y)] for x, y in obstacle.hull],
        "area": obstacle.area,
        "regions": regions(tasks, output),
    }
