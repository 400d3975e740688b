"""Mixture regions: the mode fit, the moments and the mixture Wasserstein distance MW2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from slapjax import regions


def _lp_mw2(w1, mu1, s1, w2, mu2, s2) -> float:
    """MW2 as the transport LP, solved by scipy (the reference)."""
    k1, k2 = len(w1), len(w2)
    cost = ((mu1[:, None] - mu2[None]) ** 2).sum(-1) + 2 * (s1[:, None] - s2[None]) ** 2
    a_eq = np.zeros((k1 + k2, k1 * k2))
    for i in range(k1):
        a_eq[i, i * k2 : (i + 1) * k2] = 1
    for j in range(k2):
        a_eq[k1 + j, j::k2] = 1
    res = linprog(cost.ravel(), A_eq=a_eq, b_eq=np.concatenate([w1, w2]), bounds=(0, None))
    assert res.status == 0, res.message
    return float(np.sqrt(max(res.fun, 0.0)))


def _random_mixture(rng, k, pad=0):
    w = rng.dirichlet(np.ones(k))
    mu = rng.normal(0, 1.5, (k, 3))
    s = rng.uniform(0.02, 0.6, k)
    if pad:
        w = np.concatenate([w, np.zeros(pad)])
        mu = np.concatenate([mu, rng.normal(0, 5, (pad, 3))])
        s = np.concatenate([s, rng.uniform(0.02, 0.6, pad)])
    return w, mu, s


def test_one_component_each_is_the_frechet_distance():
    rng = np.random.default_rng(0)
    mu1, mu2 = rng.normal(size=(5, 1, 3)), rng.normal(size=(5, 1, 3))
    s1, s2 = rng.uniform(0.1, 1, (5, 1)), rng.uniform(0.1, 1, (5, 1))
    w = np.ones((5, 1))
    got = regions.mixture_wasserstein(w, mu1, s1, w, mu2, s2)
    want = regions.frechet_distance(mu1[:, 0], s1[:, 0], mu2[:, 0], s2[:, 0])
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    got_np = regions.mixture_wasserstein_np(w, mu1, s1, w, mu2, s2)
    want_np = regions.frechet_distance_np(mu1[:, 0], s1[:, 0], mu2[:, 0], s2[:, 0])
    np.testing.assert_array_equal(got_np, want_np)


@pytest.mark.parametrize("k1,k2,pad", [(3, 3, 0), (2, 3, 0), (3, 1, 0), (1, 3, 1), (3, 2, 1)])
def test_matches_the_transport_lp(k1, k2, pad):
    rng = np.random.default_rng(k1 * 10 + k2 + pad)
    for _ in range(20):
        a = _random_mixture(rng, k1)
        b = _random_mixture(rng, k2 - pad if k2 > pad else k2, pad if k2 > pad else 0)
        want = _lp_mw2(*a, *b)
        got = float(regions.mixture_wasserstein(*[jnp.asarray(x, jnp.float32) for x in a + b]))
        assert got == pytest.approx(want, abs=1e-4)
        assert float(regions.mixture_wasserstein_np(*a, *b)) == pytest.approx(want, abs=1e-9)


def test_batched_over_leading_axes_like_one_at_a_time():
    rng = np.random.default_rng(3)
    mixtures = [(_random_mixture(rng, 3), _random_mixture(rng, 3, 0)) for _ in range(6)]
    parts = [a + b for a, b in mixtures]
    stack = [
        np.stack([p[i] for p in parts]).reshape((2, 3) + x.shape) for i, x in enumerate(parts[0])
    ]
    got = regions.mixture_wasserstein_np(*stack)
    assert got.shape == (2, 3)
    want = [regions.mixture_wasserstein_np(*a, *b) for a, b in mixtures]
    np.testing.assert_allclose(got.ravel(), want, rtol=1e-12)


def test_symmetric_and_zero_for_equal_mixtures_up_to_permutation():
    rng = np.random.default_rng(1)
    a, b = _random_mixture(rng, 3), _random_mixture(rng, 2)
    assert regions.mixture_wasserstein_np(*a, *b) == pytest.approx(
        regions.mixture_wasserstein_np(*b, *a), rel=1e-12
    )
    perm = np.array([2, 0, 1])
    permuted = tuple(x[perm] for x in a)
    assert float(regions.mixture_wasserstein_np(*a, *permuted)) == pytest.approx(0, abs=1e-7)
    f32 = [jnp.asarray(x, jnp.float32) for x in a + permuted]
    assert float(regions.mixture_wasserstein(*f32)) == pytest.approx(0, abs=1e-3)
    # A mode away from the rest moves the distance off zero.
    moved = (a[0], a[1] + np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]]), a[2])
    assert float(regions.mixture_wasserstein_np(*a, *moved)) > 0.1


def test_a_bimodal_target_is_far_from_its_mean():
    """The dead mean: one region between two stations is far from a two-station task."""
    w2, mu2, s2 = np.array([0.5, 0.5]), np.array([[0.0, -1, 1.6], [0, 1, 1.6]]), np.full(2, 0.1)
    mean, sigma = regions.mixture_moments(w2, mu2, s2)
    np.testing.assert_allclose(mean, [0, 0, 1.6])
    one = regions.mixture_wasserstein_np(np.ones(1), mean[None], np.array([0.1]), w2, mu2, s2)
    two = regions.mixture_wasserstein_np(w2, mu2, s2, w2, mu2, s2)
    assert one == pytest.approx(1.0, abs=1e-9) and two == pytest.approx(0.0, abs=1e-9)
    assert sigma == pytest.approx(np.sqrt(0.01 + 0.5), rel=1e-9)


def _grads(*args):
    f = lambda *x: jnp.sum(regions.mixture_wasserstein(*x))  # noqa: E731
    return jax.grad(f, argnums=range(6))(*[jnp.asarray(x, jnp.float32) for x in args])


def test_gradients_are_finite_everywhere():
    rng = np.random.default_rng(2)
    a = _random_mixture(rng, 3)
    coincident = (np.array([0.3, 0.3, 0.4]), np.tile(a[1][:1], (3, 1)), np.full(3, 0.2))
    cases = [
        a + a,  # equal mixtures: distance 0
        coincident + coincident,  # coincident components on both sides
        coincident + _random_mixture(rng, 3),
        a + _random_mixture(rng, 2, 1),  # padding
    ]
    for case in cases:
        for g in _grads(*case):
            assert np.all(np.isfinite(np.asarray(g))), case


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    a, b = _random_mixture(rng, 3), _random_mixture(rng, 3)
    g_mu = np.asarray(_grads(*a, *b)[1], np.float64)
    f = lambda mu: regions.mixture_wasserstein_np(a[0], mu, a[2], *b)  # noqa: E731
    eps = 1e-6
    for i in range(3):
        for d in range(3):
            step = np.zeros((3, 3))
            step[i, d] = eps
            fd = (f(a[1] + step) - f(a[1] - step)) / (2 * eps)
            assert g_mu[i, d] == pytest.approx(fd, abs=2e-3)


def test_too_many_components_are_refused():
    w, mu, s = np.full(5, 0.2), np.zeros((5, 3)), np.ones(5)
    with pytest.raises(ValueError, match="K1 \\* K2 <= 16"):
        regions.mixture_wasserstein_np(w, mu, s, w, mu, s)


# --- the mode fit -------------------------------------------------------------------


def _visit(rng, centre, n, spread=0.05):
    p = np.empty((n, 3))
    p[:, :2] = rng.normal(centre, spread, (n, 2))
    p[:, 2] = 1.6 + rng.normal(0, 0.01, n)
    return p


def test_fit_modes_recovers_known_clusters():
    rng = np.random.default_rng(5)
    # Station A visited twice (visits 0.2 m apart: one mode), station B once, 2 m away.
    visits = [
        _visit(rng, [1.0, 1.0], 300),
        _visit(rng, [3.0, 1.0], 200),
        _visit(rng, [1.2, 1.0], 100),
    ]
    modes = regions.fit_modes(visits)
    assert len(modes) == 2
    assert modes[0].visits == (0, 2) and modes[1].visits == (1,)
    assert modes[0].weight == pytest.approx(400 / 600, abs=0.02)
    assert modes[1].weight == pytest.approx(200 / 600, abs=0.02)
    assert np.linalg.norm(modes[0].mean[:2] - [1.05, 1.0]) < 0.02
    assert np.linalg.norm(modes[1].mean[:2] - [3.0, 1.0]) < 0.02
    assert sum(m.weight for m in modes) == pytest.approx(1.0)


def test_fit_modes_moments_are_the_single_region():
    """The modes' moment-matched region is the region fitted to all the positions at once."""
    rng = np.random.default_rng(6)
    visits = [_visit(rng, [0, 0], 50, 0.1), _visit(rng, [2, 0], 80, 0.1), _visit(rng, [0, 2], 30)]
    modes = regions.fit_modes(visits)
    assert len(modes) == 3
    mean, sigma = regions.mixture_moments(
        np.array([m.weight for m in modes]),
        np.array([m.mean for m in modes]),
        np.array([m.sigma for m in modes]),
    )
    whole = regions.fit_region(np.concatenate(visits))
    np.testing.assert_allclose(mean, whole.mean, atol=1e-12)
    assert sigma == pytest.approx(whole.sigma, rel=1e-9)


def test_fit_modes_radius_chains_and_max_modes():
    rng = np.random.default_rng(7)
    # A chain of visits 0.4 m apart is one mode under the default radius, three under 0.3 m.
    chain = [_visit(rng, [0.4 * i, 0], 20, 0.01) for i in range(3)]
    assert len(regions.fit_modes(chain)) == 1
    assert len(regions.fit_modes(chain, radius=0.3)) == 3
    # Four stations, max_modes 3: the lightest (at x=4.5) joins its nearest (x=4).
    visits = [_visit(rng, [x, 0], n, 0.01) for x, n in ((0, 40), (2, 30), (4, 20), (4.5, 0))[:3]]
    visits.append(_visit(rng, [4.6, 0], 10, 0.01))
    modes = regions.fit_modes(visits, radius=0.05, max_modes=3)
    assert [m.visits for m in modes] == [(0,), (1,), (2, 3)]
    assert modes[2].weight == pytest.approx(0.3)
    assert len(regions.fit_modes(visits, radius=0.05, max_modes=1)) == 1


def test_fit_modes_floors_sigma_and_refuses_bad_input():
    modes = regions.fit_modes([np.array([[1.0, 2.0, 1.6]])])
    assert modes[0].sigma == regions.SIGMA_FLOOR and modes[0].weight == 1.0
    with pytest.raises(ValueError, match="at least one visit"):
        regions.fit_modes([])
    with pytest.raises(ValueError, match="visit 1"):
        regions.fit_modes([np.zeros((2, 3)), np.zeros((0, 3))])
