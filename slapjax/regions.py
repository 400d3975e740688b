"""Task regions and the Fréchet distance between them, with the JAX forms the loss uses.

A task region (docs/conventions.md) is a Gaussian with a 3D mean (the head
position of the person doing the task) and an isotropic covariance sigma^2 I on
the ground plane, with no vertical spread: covariance diag(s^2, s^2, 0).

Between two such Gaussians the 2-Wasserstein (Fréchet) distance has the closed
form  d_F = sqrt(|mu1 - mu2|^2 + 2 (sigma1 - sigma2)^2), because the trace term
tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2) reduces to 2 (s1 - s2)^2 for commuting
isotropic 2x2 blocks. `frechet_distance` is the JAX form the training loss
differentiates; `frechet_distance_np` the numpy form evaluation reports.

A task done in more than one place is a mixture of such regions (modes):
`fit_modes` fits one from the visits of a task, and `mixture_wasserstein` is
the mixture Wasserstein distance MW2 of Delon and Desolneux (2020) between two
mixtures: the optimal transport between their components with the squared
Fréchet distance as the cost, whose square root is MW2. For one component
each it is the Fréchet distance.

The numpy half (fitting, frame changes, `*_np` distances, `Region`, `Mode`) lives in
`slapjax.regions_np`, which never imports JAX; every name of it is re-exported here, so
`regions.fit_region` and `regions.frechet_distance` are one import. Code that must stay
JAX-free (data preparation, the builder) imports `regions_np` itself.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from slapjax import regions_np
from slapjax.regions_np import (
    MAX_MODES,
    MODE_RADIUS,
    SIGMA_FLOOR,
    Mode,
    Region,
    fit_modes,
    fit_region,
    frechet_distance_np,
    mixture_w2_squared,
    mixture_wasserstein_np,
    region_to_ego,
    region_to_world,
)

__all__ = [
    "MAX_MODES",
    "MODE_RADIUS",
    "SIGMA_FLOOR",
    "Mode",
    "Region",
    "fit_modes",
    "fit_region",
    "frechet_distance",
    "frechet_distance_np",
    "mixture_moments",
    "mixture_wasserstein",
    "mixture_wasserstein_np",
    "region_to_ego",
    "region_to_world",
]

# Squared distances below this count as zero in `frechet_distance`; it keeps the
# square root's gradient finite when the two regions coincide.
_D2_EPS = 1e-18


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


def mixture_moments(weights, means, sigmas):
    """The one region with a mixture's first two moments: (mean [..., 3], sigma [...]).

    `regions_np.mixture_moments` on numpy or JAX arrays alike: JAX arrays (and tracers,
    as `Run.predict` traces it) give JAX arrays.
    """
    jax_input = any(isinstance(x, jnp.ndarray) for x in (weights, means, sigmas))
    return regions_np.mixture_moments(weights, means, sigmas, xp=jnp if jax_input else np)


def mixture_wasserstein(w1, mu1, sigma1, w2, mu2, sigma2):
    """MW2 between mixtures of regions, in JAX; differentiable; broadcasts over leading axes.

    w*: [..., K] weights (each mixture's sum to 1; weight-0 components are padding
    and cost nothing), mu*: [..., K, 3] means, sigma*: [..., K] ground-plane sigmas.
    For one component each it is exactly `frechet_distance`. Where the mixtures
    coincide the value is 0 with a finite (zero) gradient.
    """
    w1, mu1, sigma1 = jnp.asarray(w1), jnp.asarray(mu1), jnp.asarray(sigma1)
    w2, mu2, sigma2 = jnp.asarray(w2), jnp.asarray(mu2), jnp.asarray(sigma2)
    if w1.shape[-1] == 1 and w2.shape[-1] == 1:
        return frechet_distance(mu1[..., 0, :], sigma1[..., 0], mu2[..., 0, :], sigma2[..., 0])
    d2 = mixture_w2_squared(jnp, w1, mu1, sigma1, w2, mu2, sigma2)
    positive = ~(d2 <= _D2_EPS)
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)
