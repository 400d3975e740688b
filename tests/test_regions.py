"""The Fréchet distance against the general Gaussian 2-Wasserstein formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import linalg

from slapjax import geometry, regions

jax.config.update("jax_enable_x64", False)


def w2_gaussians(mu1, cov1, mu2, cov2):
    """General closed form: |mu1-mu2|^2 + tr(C1 + C2 - 2 (C1^1/2 C2 C1^1/2)^1/2)."""
    s1 = linalg.sqrtm(cov1)
    cross = linalg.sqrtm(s1 @ cov2 @ s1)
    d2 = np.sum((mu1 - mu2) ** 2) + np.trace(cov1 + cov2 - 2 * np.real(cross))
    return np.sqrt(max(d2, 0.0))


@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")
def test_matches_general_w2_on_random_inputs():
    rng = np.random.default_rng(0)
    for _ in range(50):
        mu1, mu2 = rng.normal(size=3), rng.normal(size=3)
        s1, s2 = rng.uniform(0.01, 2.0, size=2)
        want = w2_gaussians(mu1, np.diag([s1**2, s1**2, 0.0]), mu2, np.diag([s2**2, s2**2, 0.0]))
        got = float(regions.frechet_distance(mu1, s1, mu2, s2))
        assert got == pytest.approx(want, abs=1e-5)


def test_batched_symmetric_and_zero_at_equality():
    rng = np.random.default_rng(1)
    mu1, mu2 = rng.normal(size=(4, 7, 3)), rng.normal(size=(4, 7, 3))
    s1, s2 = rng.uniform(0.1, 1, size=(4, 7)), rng.uniform(0.1, 1, size=(4, 7))
    d12 = regions.frechet_distance(mu1, s1, mu2, s2)
    d21 = regions.frechet_distance(mu2, s2, mu1, s1)
    assert d12.shape == (4, 7)
    np.testing.assert_allclose(d12, d21, atol=1e-6)
    assert np.all(np.asarray(regions.frechet_distance(mu1, s1, mu1, s1)) == 0.0)


def test_gradient_finite_where_regions_coincide():
    mu = jnp.array([0.3, -1.0, 1.5])
    grad = jax.grad(lambda m, s: regions.frechet_distance(m, s, mu, 0.4), argnums=(0, 1))(mu, 0.4)
    for g in grad:
        assert np.all(np.isfinite(np.asarray(g)))
    # Away from equality the gradient is the unit direction of the difference.
    g_mu, _ = jax.grad(lambda m, s: regions.frechet_distance(m, s, mu, 0.4), argnums=(0, 1))(
        mu + jnp.array([0.5, 0.0, 0.0]), 0.4
    )
    np.testing.assert_allclose(g_mu, [1.0, 0.0, 0.0], atol=1e-6)


def test_fit_region_formula_and_floor():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(200, 3)) * [0.3, 0.3, 0.05] + [1.0, 2.0, 1.6]
    r = regions.fit_region(p)
    np.testing.assert_allclose(r.mean, p.mean(0))
    want = np.sqrt(np.mean(np.sum((p[:, :2] - p[:, :2].mean(0)) ** 2, axis=1)) / 2)
    assert r.sigma == pytest.approx(want)
    single = regions.fit_region(np.array([[1.0, 1.0, 1.0]]))
    assert single.sigma == regions.SIGMA_FLOOR
    with pytest.raises(ValueError, match="shape"):
        regions.fit_region(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        regions.fit_region(np.array([[np.nan, 0.0, 0.0]]))


def test_region_sigma_unchanged_and_distance_invariant_under_frame_change():
    rng = np.random.default_rng(3)
    mean, sigma = rng.normal(size=(5, 3)), rng.uniform(0.1, 1, size=5)
    origin, yaw = rng.normal(size=3), 1.234
    m_ego, s_ego = regions.region_to_ego(mean, sigma, origin, yaw)
    np.testing.assert_array_equal(s_ego, sigma)
    m_back, _ = regions.region_to_world(m_ego, s_ego, origin, yaw)
    np.testing.assert_allclose(m_back, mean, atol=1e-12)
    # d_F is a distance between regions, so a common rigid frame change keeps it.
    d_world = regions.frechet_distance(mean[0], sigma[0], mean[1], sigma[1])
    d_ego = regions.frechet_distance(m_ego[0], s_ego[0], m_ego[1], s_ego[1])
    assert float(d_ego) == pytest.approx(float(d_world), abs=1e-5)
    r = regions.Region(mean[0], float(sigma[0])).to_ego(origin, yaw)
    assert r.sigma == sigma[0]
    np.testing.assert_allclose(r.mean, geometry.world_to_ego(mean[0], origin, yaw))


def test_nan_inputs_are_not_hidden():
    assert np.isnan(
        float(regions.frechet_distance(np.array([np.nan, 0, 0]), 0.1, np.zeros(3), 0.1))
    )
