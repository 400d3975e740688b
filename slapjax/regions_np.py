"""Task regions in numpy: fitting them, moving them between frames, and their distances.

A task region (docs/conventions.md) is a Gaussian with a 3D mean (the head
position of the person doing the task) and an isotropic covariance sigma^2 I on
the ground plane, with no vertical spread: covariance diag(s^2, s^2, 0).

Between two such Gaussians the 2-Wasserstein (Fréchet) distance has the closed
form  d_F = sqrt(|mu1 - mu2|^2 + 2 (sigma1 - sigma2)^2), because the trace term
tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2) reduces to 2 (s1 - s2)^2 for commuting
isotropic 2x2 blocks.

A task done in more than one place is a mixture of such regions (modes):
`fit_modes` fits one from the visits of a task, and `mixture_wasserstein_np` is
the mixture Wasserstein distance MW2 of Delon and Desolneux (2020) between two
mixtures: the optimal transport between their components with the squared
Fréchet distance as the cost, whose square root is MW2. For one component
each it is the Fréchet distance.

This module imports numpy and scipy (through `slapjax.geometry`), never JAX, so that
data preparation (`prepare --jobs` workers), the dataset builder and evaluation pay no
JAX import for it. `slapjax.regions` adds the differentiable JAX forms the training
loss uses and re-exports every name here.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np

from slapjax import geometry

# Smallest sigma a fitted region may have (metres): a task seen from a single
# still position would otherwise get sigma = 0.
SIGMA_FLOOR = 0.02

# `fit_modes` defaults (prepare's --mode-radius and --max-modes): visits whose centres
# lie within MODE_RADIUS metres of each other (on the ground plane) are one mode.
MODE_RADIUS = 0.5
MAX_MODES = 3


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


def frechet_distance_np(mu1, sigma1, mu2, sigma2) -> np.ndarray:
    """Fréchet distance between regions, in numpy float64; broadcasts over batch dims.

    The same closed form as `slapjax.regions.frechet_distance` (JAX, for the loss), for
    evaluation: NaN inputs give NaN.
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


def mixture_moments(weights, means, sigmas, xp=np):
    """The one region with a mixture's first two moments: (mean [..., 3], sigma [...]).

    mean = sum_k w_k mu_k and sigma^2 = sum_k w_k (sigma_k^2 + |mu_k - mean|_xy^2 / 2),
    the ground-plane spread `fit_region` would fit to samples of the mixture. `xp` is the
    array module (numpy here; `slapjax.regions.mixture_moments` passes jax.numpy for JAX
    arrays).
    """
    w, mu, s = xp.asarray(weights), xp.asarray(means), xp.asarray(sigmas)
    mean = xp.sum(w[..., None] * mu, axis=-2)
    d2 = xp.sum((mu[..., :2] - mean[..., None, :2]) ** 2, axis=-1)
    return mean, xp.sqrt(xp.sum(w * (s**2 + d2 / 2.0), axis=-1))


# --- modes: a task's region as a mixture ----------------------------------------------


@dataclasses.dataclass(frozen=True)
class Mode:
    """One place a task is done: its share of the task's still frames and its region."""

    weight: float
    mean: np.ndarray
    sigma: float
    visits: tuple[int, ...]  # indices of the visits (segments) merged into this mode

    def to_json(self) -> dict:
        return {
            "weight": float(self.weight),
            "mean": [float(v) for v in self.mean],
            "sigma": float(self.sigma),
        }


def _root(parent: list[int], i: int) -> int:
    """The representative of i's set in a union-find forest."""
    while parent[i] != i:
        i = parent[i]
    return i


def fit_modes(
    visits,
    radius: float = MODE_RADIUS,
    max_modes: int = MAX_MODES,
    sigma_floor: float = SIGMA_FLOOR,
) -> list[Mode]:
    """Fits a task's modes to its visits: a list of camera positions [n_i > 0, 3], one per visit.

    Visits whose centres lie within `radius` of each other on the ground plane
    are merged into one mode (single linkage: a chain of close visits is one
    mode). Each mode is `fit_region` of its visits' pooled positions and weighs
    its share of all positions. While there are more than `max_modes`, the
    lightest mode is merged into the one whose mean is nearest to its own.
    Modes come by decreasing weight (ties: the earliest visit first).
    """
    points = [np.asarray(v, np.float64) for v in visits]
    if not points:
        raise ValueError("fit_modes needs at least one visit")
    for i, p in enumerate(points):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"fit_modes: visit {i} needs positions [N>0, 3], got {p.shape}")
    if radius < 0 or max_modes < 1:
        raise ValueError(
            f"fit_modes needs radius >= 0 and max_modes >= 1, got {radius}, {max_modes}"
        )
    centres = np.array([p[:, :2].mean(axis=0) for p in points])
    # Single linkage: union-find over the pairs of visits closer than the radius.
    parent = list(range(len(points)))
    for i, j in itertools.combinations(range(len(points)), 2):
        if np.linalg.norm(centres[i] - centres[j]) <= radius:
            parent[_root(parent, j)] = _root(parent, i)
    groups: dict[int, list[int]] = {}
    for i in range(len(points)):
        groups.setdefault(_root(parent, i), []).append(i)
    clusters = sorted(groups.values())
    total = sum(len(p) for p in points)

    def fit(members) -> Mode:
        pooled = np.concatenate([points[i] for i in members])
        region = fit_region(pooled, sigma_floor)
        return Mode(len(pooled) / total, region.mean, region.sigma, tuple(sorted(members)))

    modes = [fit(c) for c in clusters]
    while len(modes) > max_modes:
        light = min(range(len(modes)), key=lambda k: (modes[k].weight, -modes[k].visits[0]))
        others = [k for k in range(len(modes)) if k != light]
        near = min(others, key=lambda k: np.linalg.norm(modes[k].mean[:2] - modes[light].mean[:2]))
        merged = fit(modes[near].visits + modes[light].visits)
        modes = [m for k, m in enumerate(modes) if k not in (light, near)] + [merged]
    return sorted(modes, key=lambda m: (-m.weight, m.visits[0]))


# --- the mixture Wasserstein distance ---------------------------------------------------
#
# MW2^2 is a small transport problem: min <P, C> over the couplings P >= 0 of the two weight
# vectors, C_ij the squared Fréchet distance between component i and component j. Its optimum
# lies at a vertex of the transport polytope, and every vertex is the unique coupling
# supported on a spanning tree of the bipartite graph K_{K1,K2}. For the few components of a
# task (K1 * K2 <= 16) all spanning trees are enumerated once; each tree's coupling is a fixed
# linear map of the weights, and MW2^2 is the least cost among the trees whose coupling is
# non-negative. That is exact, runs as a handful of small einsums under jit, and its gradient
# is the envelope gradient: the optimal coupling for the costs and the tree's dual potentials
# for the weights.

_MAX_PAIRS = 16  # K1 * K2 above this: too many spanning trees to enumerate
_FLOW_TOL = 1e-6  # a coupling entry above -_FLOW_TOL counts as non-negative


@functools.cache
def _spanning_trees(k1: int, k2: int) -> tuple[np.ndarray, np.ndarray]:
    """(edges [N, k1 + k2 - 1] into the flattened k1 x k2 grid, maps [N, E, k1 + k2]).

    maps[t] @ concat(w1, w2) is the coupling on tree t's edges.
    """
    if k1 * k2 > _MAX_PAIRS:
        raise ValueError(
            f"mixture_wasserstein supports K1 * K2 <= {_MAX_PAIRS} components, got {k1} x {k2}"
        )
    n_edges = k1 + k2 - 1
    edges, maps = [], []
    for subset in itertools.combinations(range(k1 * k2), n_edges):
        parent = list(range(k1 + k2))
        acyclic = True
        for e in subset:
            a, b = _root(parent, e // k2), _root(parent, k1 + e % k2)
            if a == b:
                acyclic = False
                break
            parent[a] = b
        if not acyclic:  # n_edges acyclic edges on k1 + k2 nodes: a spanning tree
            continue
        incidence = np.zeros((k1 + k2, n_edges))
        for col, e in enumerate(subset):
            incidence[e // k2, col] = 1.0
            incidence[k1 + e % k2, col] = 1.0
        edges.append(subset)
        maps.append(np.linalg.pinv(incidence))
    return np.array(edges, np.int32), np.array(maps)


def mixture_w2_squared(xp, w1, mu1, sigma1, w2, mu2, sigma2):
    """MW2^2 for numpy (`xp = np`) or JAX (`xp = jnp`) arrays, broadcast over leading axes.

    Written once for both array modules: `slapjax.regions.mixture_wasserstein` calls it
    with jax.numpy (under jit, differentiated), `mixture_wasserstein_np` with numpy.
    """
    k1, k2 = w1.shape[-1], w2.shape[-1]
    cost = xp.sum((mu1[..., :, None, :] - mu2[..., None, :, :]) ** 2, axis=-1)
    cost = cost + 2.0 * (sigma1[..., :, None] - sigma2[..., None, :]) ** 2  # [..., K1, K2]
    lead = np.broadcast_shapes(w1.shape[:-1], w2.shape[:-1], cost.shape[:-2])
    weights = xp.concatenate(
        [xp.broadcast_to(w1, lead + (k1,)), xp.broadcast_to(w2, lead + (k2,))], axis=-1
    )
    edges, maps = _spanning_trees(k1, k2)
    flows = xp.einsum("tem,...m->...te", xp.asarray(maps, weights.dtype), weights)
    cost = xp.broadcast_to(cost, lead + (k1, k2)).reshape(lead + (k1 * k2,))
    tree_cost = xp.sum(flows * cost[..., edges], axis=-1)  # [..., N]
    min_flow = xp.min(flows, axis=-1)
    feasible = min_flow >= -_FLOW_TOL
    # A feasible tree always exists; rounding could in principle hide it, and then the
    # least infeasible tree stands in.
    best = xp.where(
        xp.any(feasible, axis=-1),
        xp.argmin(xp.where(feasible, tree_cost, xp.inf), axis=-1),
        xp.argmax(min_flow, axis=-1),
    )
    return xp.take_along_axis(tree_cost, best[..., None], axis=-1)[..., 0]


def mixture_wasserstein_np(w1, mu1, sigma1, w2, mu2, sigma2) -> np.ndarray:
    """MW2 between mixtures of regions, in numpy float64 (as `slapjax.regions.mixture_wasserstein`).

    w*: [..., K] weights (weight-0 components are padding), mu*: [..., K, 3] means,
    sigma*: [..., K] ground-plane sigmas; for one component each it is
    `frechet_distance_np`.
    """
    args = [np.asarray(x, np.float64) for x in (w1, mu1, sigma1, w2, mu2, sigma2)]
    if args[0].shape[-1] == 1 and args[3].shape[-1] == 1:
        _, mu1, sigma1, _, mu2, sigma2 = args
        return frechet_distance_np(mu1[..., 0, :], sigma1[..., 0], mu2[..., 0, :], sigma2[..., 0])
    return np.sqrt(np.maximum(mixture_w2_squared(np, *args), 0.0))
