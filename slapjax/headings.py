"""Which way a person faces while doing a task: a von Mises heading, in numpy.

A task's heading (docs/conventions.md, "Headings") is the yaw a person faces while doing it,
about the world's vertical axis, in radians wrapped to (-pi, pi]: the same yaw as the
egocentric frame's (`slapjax.geometry.ego_frame`, scene.json frames[].yaw). `prepare` fits it
to the camera yaw of the task's still frames as a von Mises distribution, a mean direction
and a concentration kappa >= 0 (0: no preferred direction; large: a circular standard
deviation of about 1 / sqrt(kappa) rad). A direction at world yaw phi has the yaw
wrap(phi - yaw) in the egocentric frame of a view of yaw `yaw` (`to_ego`), because
p_ego = Rz(yaw)^T (p - c) turns every direction by -yaw.

The fit is the maximum-likelihood one, as `scipy.stats.vonmises.fit` gives with the scale
fixed at 1: the mean is the circular mean (the direction of the resultant of the unit
vectors), and kappa solves A1(kappa) = I1(kappa) / I0(kappa) = R for the mean resultant
length R. R = 1 (every yaw the same, or one frame) would make kappa infinite; it is capped at
`KAPPA_MAX`. R = 0 (no preferred direction) gives kappa 0 and mean 0.

This module imports numpy and scipy only, never JAX: `prepare`'s worker processes and the
dataset builder use it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special

# The largest kappa `fit` returns (a circular standard deviation of about 0.57 degrees): the
# MLE of yaws that are all equal is infinite, and a scene.json holds finite numbers.
KAPPA_MAX = 1e4


def wrap(a):
    """Angles (radians, any shape) wrapped to (-pi, pi]; floats stay floats."""
    a = np.asarray(a, np.float64)
    out = np.pi - np.mod(np.pi - a, 2 * np.pi)
    # mod may round a tiny negative up to 2 pi, which would give -pi.
    out = np.where(out <= -np.pi, out + 2 * np.pi, out)
    return float(out) if out.ndim == 0 else out


def mean_resultant(yaws, weights=None) -> tuple[float, float]:
    """(circular mean, mean resultant length R in [0, 1]) of `yaws` [N] under `weights` [N].

    Raises ValueError for no yaws, a non-finite yaw, or weights that are negative, non-finite,
    of another length or all zero.
    """
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    if not len(yaws):
        raise ValueError("heading fit needs at least one yaw")
    if not np.isfinite(yaws).all():
        raise ValueError(f"heading fit: yaws must be finite, got {yaws[~np.isfinite(yaws)][:3]}")
    if weights is None:
        w = np.ones_like(yaws)
    else:
        w = np.asarray(weights, np.float64).reshape(-1)
        if w.shape != yaws.shape:
            raise ValueError(f"heading fit: {len(w)} weights for {len(yaws)} yaws")
        if not (np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0):
            raise ValueError("heading fit: weights must be finite, >= 0 and not all zero")
    c, s = np.sum(w * np.cos(yaws)), np.sum(w * np.sin(yaws))
    r = math.hypot(c, s) / float(w.sum())
    return (wrap(math.atan2(s, c)) if r > 0 else 0.0), min(r, 1.0)


def a1(kappa):
    """A1(kappa) = I1(kappa) / I0(kappa), the mean resultant length of a von Mises."""
    kappa = np.asarray(kappa, np.float64)
    return special.i1e(kappa) / special.i0e(kappa)


def kappa_from_r(r: float) -> float:
    """The kappa whose von Mises has mean resultant length `r` (A1^-1), capped at KAPPA_MAX."""
    if not 0.0 <= r <= 1.0:
        raise ValueError(f"mean resultant length must be in [0, 1], got {r!r}")
    if r == 0.0:
        return 0.0
    if r >= a1(KAPPA_MAX):
        return KAPPA_MAX
    return float(optimize.brentq(lambda k: a1(k) - r, 0.0, KAPPA_MAX, xtol=1e-12, rtol=1e-12))


def fit(yaws, weights=None) -> tuple[float, float]:
    """(mean, kappa): the maximum-likelihood von Mises of `yaws` (radians; optional `weights`).

    The mean is wrapped to (-pi, pi]; kappa >= 0, at most KAPPA_MAX (module docstring).
    """
    mean, r = mean_resultant(yaws, weights)
    return mean, kappa_from_r(r)


def to_ego(mean_world, yaw_image):
    """A world-frame heading as seen in the egocentric frame of a view of yaw `yaw_image`:
    wrap(mean_world - yaw_image) (broadcast). A view turned by theta sees it shifted by -theta.
    """
    return wrap(np.asarray(mean_world, np.float64) - np.asarray(yaw_image, np.float64))


def to_world(mean_ego, yaw_image):
    """`to_ego`'s inverse: wrap(mean_ego + yaw_image), the world yaw of an egocentric heading."""
    return wrap(np.asarray(mean_ego, np.float64) + np.asarray(yaw_image, np.float64))


def to_json(mean: float, kappa: float) -> dict:
    """scene.json's `heading` object: {"mean": world yaw, "kappa": concentration}."""
    return {"mean": float(mean), "kappa": float(kappa)}
