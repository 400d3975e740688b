"""tests/tolerances.py: float32 rounding noise passes, outliers like issue 30's pass, bugs fail."""

import numpy as np
import pytest
from tolerances import (
    EPS,
    FORWARD,
    GRADIENT,
    TRAINED,
    assert_close,
    assert_trees_close,
    close_report,
)

KINDS = [FORWARD, GRADIENT, TRAINED]


def two_programs(n, k=64, seed=0):
    """One float32 function computed twice: n dot products of length k, summed in two orders."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, k)).astype(np.float32)
    b = rng.normal(size=k).astype(np.float32)
    forward = a @ b
    backward = a[:, ::-1] @ b[::-1]
    return forward, backward


def rounded(desired, seed=1, ulps=1.0):
    """`desired` with independent relative rounding noise of `ulps` float32 steps."""
    noise = np.random.default_rng(seed).normal(size=desired.shape) * ulps * EPS
    return (desired * (1 + noise)).astype(np.float32)


def test_two_summation_orders_differ_yet_are_close():
    forward, backward = two_programs(100_000)
    assert not np.array_equal(forward, backward)  # the orders round differently...
    for ulps in KINDS:
        assert_close(forward, backward, ulps=ulps)  # ...by float32 rounding


def test_issue_30s_gradient_outlier_passes_where_the_fixed_tolerance_failed():
    # 1,581,056 token-embedding gradient elements up to 5.4, one of them off by 1.4e-6.
    rng = np.random.default_rng(2)
    desired = rng.uniform(-5.4, 5.4, 1_581_056).astype(np.float32)
    desired[rng.random(desired.size) < 0.99] = 0  # most rows of the table get no gradient
    actual = rounded(desired)
    actual[123] = desired[123] + np.float32(1.4e-6)
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(actual, desired, rtol=1e-6, atol=1e-6)
    assert_close(actual, desired, ulps=GRADIENT)


def test_issue_30s_trained_weight_outlier_passes_where_the_fixed_tolerance_failed():
    # 4,096 head weights up to 0.29 after 3 Adam steps, one moved 1.2e-5 by amplified noise.
    rng = np.random.default_rng(3)
    desired = rng.uniform(-0.29, 0.29, 4096).astype(np.float32)
    actual = rounded(desired, ulps=4)
    actual[7] = desired[7] + np.float32(1.2e-5)
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(actual, desired, atol=1e-5)
    assert_close(actual, desired, ulps=TRAINED)


@pytest.mark.parametrize("ulps", KINDS)
def test_a_relative_error_of_1e3_fails(ulps):
    _, desired = two_programs(10_000)
    with pytest.raises(AssertionError, match="bulk"):
        assert_close(desired * (1 + 1e-3), desired, ulps=ulps)


@pytest.mark.parametrize("ulps", KINDS)
def test_one_wrong_element_fails(ulps):
    forward, backward = two_programs(10_000)
    wrong = forward.copy()
    wrong[17] += 1e-2 * np.abs(backward).max()
    assert "element: 1 of 10000" in close_report(wrong, backward, ulps=ulps)


def test_a_dropped_term_fails():
    # A bug that drops one of the 64 terms of each dot product (a layer left out, say).
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(1000, 64)).astype(np.float32), rng.normal(size=64).astype(np.float32)
    with pytest.raises(AssertionError):
        assert_close(a[:, 1:] @ b[1:], a @ b, ulps=TRAINED)


def test_shapes_and_non_finite_values_must_agree():
    x = np.array([1.0, np.nan, np.inf], np.float32)
    assert_close(x, x.copy(), ulps=1)
    assert close_report(x[:2], x, ulps=1).startswith("shapes differ")
    assert close_report(np.array([1.0, 0.0, np.inf]), x, ulps=1) == "non-finite values differ"


def test_leaves_zero_in_exact_arithmetic_are_compared_at_the_trees_scale():
    # A gradient that vanishes by symmetry (an attention key bias) is rounding noise.
    _, kernel = two_programs(1000)
    noise = (np.random.default_rng(5).normal(size=32) * 1e-8).astype(np.float32)
    desired = {"kernel": kernel, "k_proj": {"bias": noise}}
    actual = {"kernel": rounded(kernel), "k_proj": {"bias": -noise}}
    with pytest.raises(AssertionError, match=r"\['k_proj'\]\['bias'\]"):
        assert_trees_close(actual, desired, ulps=GRADIENT)
    assert_trees_close(actual, desired, ulps=GRADIENT, zero=lambda key: "k_proj" in key)
    # ... which still catches a wrong value there.
    actual["k_proj"]["bias"] = noise + 1e-2 * np.abs(kernel).max()
    with pytest.raises(AssertionError):
        assert_trees_close(actual, desired, ulps=GRADIENT, zero=lambda key: "k_proj" in key)
