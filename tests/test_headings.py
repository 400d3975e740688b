"""slapjax.headings: the von Mises fit of a task's facing, and headings in the ego frame."""

import math

import numpy as np
import pytest
from scipy import stats

from slapjax import geometry, headings


def circular_distance(a, b):
    return np.abs(headings.wrap(np.asarray(a) - np.asarray(b)))


def test_wrap_range_and_ends():
    a = np.linspace(-20, 20, 4001)
    w = headings.wrap(a)
    assert (w > -np.pi).all() and (w <= np.pi).all()
    # The same direction: cos and sin unchanged.
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    for x in (np.pi, -np.pi, 3 * np.pi, -3 * np.pi):
        assert headings.wrap(x) == pytest.approx(np.pi)
    assert isinstance(headings.wrap(0.5), float) and headings.wrap(0.5) == 0.5
    # A hair below -pi lands just below +pi, never at -pi.
    assert headings.wrap(-np.pi - 1e-17) == pytest.approx(np.pi)


@pytest.mark.parametrize(
    "mu, kappa",
    [(0.3, 4.0), (-2.0, 40.0), (np.pi - 0.05, 25.0), (-np.pi + 0.02, 200.0), (np.pi, 1.0)],
)
def test_fit_recovers_mean_and_kappa(mu, kappa):
    """A generated sample's fit lies within 5 standard errors of the truth (the MLE's asymptotic
    ones), and equals scipy.stats.vonmises.fit on the same sample; the means near +-pi wrap."""
    n = 20000
    rng = np.random.default_rng(int(kappa))
    yaws = headings.wrap(stats.vonmises.rvs(kappa, loc=mu, size=n, random_state=rng))
    mean, k = headings.fit(yaws)
    a1 = headings.a1(kappa)
    # Fisher information per sample: kappa * A1 for the mean, A1'(kappa) = 1 - A1/kappa - A1^2.
    se_mean = 1.0 / math.sqrt(n * kappa * a1)
    se_kappa = 1.0 / math.sqrt(n * (1.0 - a1 / kappa - a1**2))
    assert -np.pi < mean <= np.pi
    assert circular_distance(mean, mu) < 5 * se_mean
    assert abs(k - kappa) < 5 * se_kappa
    # Near +-pi a naive arithmetic mean of the wrapped yaws is far off; the circular one is not.
    if abs(mu) > 3:
        assert circular_distance(np.mean(yaws), mu) > 1.0
    k_ref, loc_ref, _ = stats.vonmises.fit(yaws, fscale=1)
    assert circular_distance(mean, loc_ref) < 1e-9
    assert k == pytest.approx(k_ref, rel=1e-6)


def test_fit_weights_are_repeats():
    rng = np.random.default_rng(3)
    yaws = rng.uniform(-np.pi, np.pi, 7) * 0.3 + 2.9
    counts = rng.integers(1, 5, 7)
    a = headings.fit(yaws, weights=counts)
    b = headings.fit(np.repeat(yaws, counts))
    assert circular_distance(a[0], b[0]) < 1e-12
    assert a[1] == pytest.approx(b[1], rel=1e-9)
    # A zero weight leaves the yaw out.
    c = headings.fit(np.append(yaws, 0.0), weights=np.append(counts, 0))
    assert circular_distance(c[0], a[0]) < 1e-12 and c[1] == pytest.approx(a[1], rel=1e-9)


def test_fit_limits():
    # One yaw (or all equal): that direction, kappa capped.
    assert headings.fit([3.0]) == (pytest.approx(3.0), headings.KAPPA_MAX)
    assert headings.fit([-np.pi] * 4)[0] == pytest.approx(np.pi)
    # Evenly spread: no preferred direction.
    mean, kappa = headings.fit(np.arange(4) * np.pi / 2)
    assert kappa == pytest.approx(0.0, abs=1e-9)
    # Kappa grows as the spread shrinks; the circular sd is about 1/sqrt(kappa) when small.
    rng = np.random.default_rng(0)
    noise = rng.normal(size=5000)
    k = [headings.fit(1.0 + s * noise)[1] for s in (0.5, 0.1, 0.02)]
    assert k[0] < k[1] < k[2]
    assert 1 / math.sqrt(k[2]) == pytest.approx(0.02, rel=0.05)


@pytest.mark.parametrize(
    "yaws, weights, match",
    [
        ([], None, "at least one"),
        ([0.0, float("nan")], None, "finite"),
        ([0.0, 1.0], [1.0], "2 yaws"),
        ([0.0, 1.0], [1.0, -1.0], ">= 0"),
        ([0.0, 1.0], [0.0, 0.0], "not all zero"),
    ],
)
def test_fit_refuses_bad_input(yaws, weights, match):
    with pytest.raises(ValueError, match=match):
        headings.fit(yaws, weights)


def test_to_ego_rotates_with_the_viewer():
    """A view turned by theta sees every heading shifted by -theta; to_world undoes to_ego."""
    rng = np.random.default_rng(7)
    means = rng.uniform(-np.pi, np.pi, 9)
    yaw = rng.uniform(-np.pi, np.pi)
    before = headings.to_ego(means, yaw)
    for theta in (0.4, -2.5, np.pi, 7.0):
        after = headings.to_ego(means, yaw + theta)
        assert circular_distance(after, before - theta).max() < 1e-12
        assert ((after > -np.pi) & (after <= np.pi)).all()
    np.testing.assert_allclose(
        circular_distance(headings.to_world(before, yaw), means), 0.0, atol=1e-12
    )


def test_to_ego_agrees_with_the_ego_frame_of_points():
    """The ego heading is the direction a world vector at that yaw has after
    geometry.world_to_ego (docs/conventions.md: p_ego = Rz(yaw)^T (p - c))."""
    rng = np.random.default_rng(8)
    phi, yaw = rng.uniform(-np.pi, np.pi, (2, 50))
    origin = rng.normal(size=(50, 3))
    ahead = origin + np.stack([np.cos(phi), np.sin(phi), np.zeros(50)], -1)
    p = geometry.world_to_ego(ahead, origin, yaw)
    want = np.arctan2(p[:, 1], p[:, 0])
    assert circular_distance(headings.to_ego(phi, yaw), want).max() < 1e-12
