"""Task regions and the Fréchet distance between them.

A task region (docs/conventions.md) is a Gaussian with a 3D mean (the head
position of the person doing the task) and an isotropic covariance sigma^2 I on
the ground plane, with no vertical spread: covariance diag(s^2, s^2, 0).

Between two such Gaussians the 2-Wasserstein (Fréchet) distance has the closed
form  d_F = sqrt(|mu1 - mu2|^2 + 2 (sigma1 - sigma2)^2), because the trace term
tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2) reduces to 2 (s1 - s2)^2 for commuting
isotropic 2x2 blocks. `frechet_distance` is the JAX form the training loss
differentiates; `frechet_distance_np` the numpy form evaluation reports.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from slapjax import geometry

# Smallest sigma a fitted region may have (metres): a task seen from a single
# still position would otherwise get sigma = 0.
SIGMA_FLOOR = 0.02

# Squared distances below this count as zero in `frechet_distance`; it keeps the
# square root's gradient finite when the two regions coincide.
_D2_EPS = 1e-18


@dataclasses.dataclass(frozen=True)
class Region:
    """A task region: mean [3] (metres) and ground-plane sigma (metres)."""

    mean: np.ndarray
    sigma: float

    def to_ego(self, origin, yaw) -> Region:
        mean, sigma = region_to_ego(self.mean, self.sigma, origin, yaw)
        return Region(mean, float(sigma))

    def to_json(self) -> dict:
        return {"mean": [float(v) for v in self.mean], "sigma": float(self.sigma)}


def fit_region(positions, sigma_floor: float = SIGMA_FLOOR) -> Region:
    """Fits a region to camera positions [N, 3].

    mu is the mean position; sigma = sqrt(mean squared horizontal distance to mu
    / 2), i.e. the per-axis standard deviation of an isotropic 2D Gaussian with
    the same spread, floored at `sigma_floor`.
    """
    p = np.asarray(positions, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"fit_region needs positions of shape [N>0, 3], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("fit_region got non-finite positions")
    mean = p.mean(axis=0)
    d2 = np.sum((p[:, :2] - mean[:2]) ** 2, axis=1)
    sigma = max(float(np.sqrt(d2.mean() / 2.0)), sigma_floor)
    return Region(mean, sigma)


def frechet_distance(mu1, sigma1, mu2, sigma2):
    """Fréchet distance between regions, in JAX; broadcasts over batch dims.

    mu*: [..., 3], sigma*: [...]. Differentiable everywhere: where the regions
    coincide the value is 0 and the gradient is 0 (a plain sqrt would give an
    infinite gradient there).
    """
    mu1, mu2 = jnp.asarray(mu1), jnp.asarray(mu2)
    d2 = jnp.sum((mu1 - mu2) ** 2, axis=-1) + 2.0 * (jnp.asarray(sigma1) - jnp.asarray(sigma2)) ** 2
    # Written as "not <=" so that NaN inputs stay NaN instead of reading as 0.
    positive = ~(d2 <= _D2_EPS)
    # The inner where keeps sqrt away from 0 so its gradient is finite on the
    # branch that the outer where discards.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)


def frechet_distance_np(mu1, sigma1, mu2, sigma2) -> np.ndarray:
    """Fréchet distance between regions, in numpy float64; broadcasts over batch dims.

    The same closed form as `frechet_distance`, for evaluation: NaN inputs give NaN.
    """
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    d2 = np.sum((mu1 - mu2) ** 2, axis=-1)
    d2 = d2 + 2.0 * (np.asarray(sigma1, np.float64) - np.asarray(sigma2, np.float64)) ** 2
    return np.sqrt(d2)


def region_to_ego(mean_world, sigma, origin, yaw):
    """Moves regions into egocentric frames: (mean_ego [..., 3], sigma [...]).

    The frame change is a rotation about the vertical plus a translation, so the
    isotropic ground-plane sigma is unchanged.
    """
    mean = geometry.world_to_ego(mean_world, origin, yaw)
    return mean, np.broadcast_to(np.asarray(sigma, np.float64), mean.shape[:-1]).copy()


def region_to_world(mean_ego, sigma, origin, yaw):
    """Inverse of `region_to_ego`."""
    mean = geometry.ego_to_world(mean_ego, origin, yaw)
    return mean, np.broadcast_to(np.asarray(sigma, np.float64), mean.shape[:-1]).copy()
