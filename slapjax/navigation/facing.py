"""Which way the robot faces when it arrives: the predicted heading, and the truth's.

A run trained with `model.heading` (`slapjax.run.Run.heading`) answers, per region (per
mode), a von Mises heading in the view's egocentric frame (`Run.predict_heading`); the
robot turns on the spot to it at the end of its path. Any other model ends facing along
the path's last step (`arrival_yaw`).

  * The heading of the goal (`goal_heading`): each view's heading of its mode nearest the
    goal mode's (fused) world mean, moved into the world (`slapjax.headings.to_world`), and
    the views within `AGREE` m of that mean combined as a product of von Mises densities
    (sum of kappa e^{i mean}: its direction and length are the product's mean and kappa);
    when no view's mode is that close, the nearest view's. One view: its heading of the goal
    mode. So the views that predicted the place navigated to say which way to face there,
    each by its confidence.
  * The truth (`true_heading`): the task table's world heading (tasks.json `heading`, from
    the demonstrations' still frames) of the task's mode nearest the path's end; a task
    done at two stations is faced as it was at the one reached.
  * An episode's heading is within `HEADING_TOLERANCE` (30 degrees) or not; navigation's
    heading success is position success and that (`slapjax.navigation`'s docstring).
"""

from __future__ import annotations

import numpy as np

from slapjax import headings

HEADING_TOLERANCE = np.radians(30.0)  # rad: an arrival facing within this is facing the task
AGREE = 0.5  # m: a view whose mode lies this close to the goal's mean votes on its heading


def has_heading(model) -> bool:
    """Whether the model answers headings (a `Run` trained with model.heading)."""
    return bool(getattr(model, "heading", False))


def view_headings(model, images, texts) -> tuple[np.ndarray, np.ndarray]:
    """(mean [N, T, K] ego-frame yaw, kappa [N, T, K]) of `texts` in N images [N, H, W, 3];
    K = 1 for a unimodal run (`Run.predict_heading` answers [N, T] then)."""
    mean, kappa = (np.asarray(x, np.float64) for x in model.predict_heading(images, list(texts)))
    if mean.ndim == 2:
        mean, kappa = mean[..., None], kappa[..., None]
    return mean, kappa


def goal_heading(mean_ego, kappa, view_yaws, means_world, goal_mean) -> tuple[float, float]:
    """(world yaw, kappa) to face at the goal (module docstring).

    mean_ego, kappa [N, K]: one task's headings per view and mode; view_yaws [N]: the
    views' egocentric yaws; means_world [N, K, 2]: the views' modes in the world; goal_mean
    [2]: the mean of the mode navigated to.
    """
    mean_ego = np.asarray(mean_ego, np.float64)
    kappa = np.asarray(kappa, np.float64)
    world = headings.to_world(mean_ego, np.asarray(view_yaws, np.float64)[:, None])
    d = np.linalg.norm(np.asarray(means_world, np.float64) - np.asarray(goal_mean), axis=-1)
    k = np.argmin(d, axis=1)  # each view's mode nearest the goal
    rows = np.arange(len(k))
    d, world, kappa = d[rows, k], world[rows, k], kappa[rows, k]
    votes = d <= AGREE
    if not votes.any():
        votes = d == d.min()
    if votes.sum() == 1:
        i = int(np.flatnonzero(votes)[0])
        return float(world[i]), float(kappa[i])
    z = np.sum(kappa[votes] * np.exp(1j * world[votes]))
    return headings.wrap(float(np.angle(z))), float(np.abs(z))


def true_heading(task: dict, end_xy) -> float | None:
    """The world heading of the task-table row's mode nearest `end_xy` [2] (its own heading
    when it lists no modes); None for a row without headings (a dataset built without)."""
    if "heading" not in task:
        return None
    modes = [m for m in task.get("modes", ()) if "heading" in m]
    if not modes:
        return float(task["heading"]["mean"])
    d = [np.linalg.norm(np.asarray(m["mean"][:2]) - np.asarray(end_xy)[:2]) for m in modes]
    return float(modes[int(np.argmin(d))]["heading"]["mean"])


def arrival_yaw(path, start_yaw: float) -> float:
    """The direction of the path's last step [2] of non-zero length (`start_yaw` if none)."""
    path = np.asarray(path, np.float64).reshape(-1, 2)
    steps = np.diff(path, axis=0)
    moved = np.flatnonzero(np.linalg.norm(steps, axis=-1) > 1e-9)
    if not len(moved):
        return headings.wrap(float(start_yaw))
    dx, dy = steps[moved[-1]]
    return float(np.arctan2(dy, dx))


def error(yaw: float, truth: float) -> float:
    """|wrap(yaw - truth)| in radians, in [0, pi]."""
    return float(abs(headings.wrap(float(yaw) - float(truth))))
