"""How close two float32 programs' results must be: tolerances derived from float32 itself.

Two programs that compute one function in float32 in different ways (scanned or unrolled
layers, rematerialised or not, one device or a mesh, batched or one at a time, JAX or
PyTorch) round differently, and XLA:CPU picks its kernels by processor, so how differently
depends on the machine. A fixed `atol=1e-6` on every element bets on the worst element of the
array on the worst machine: issue 30's fresh clone failed two tests on another machine of the
same kind, 1 of 1,581,056 gradient elements off by 1.4e-6 (of values up to 5.4) and 1 of 4,096
trained head weights off by 1.2e-5 (of values up to 0.29).

`assert_close(actual, desired, ulps=U)` states instead how many float32 roundings apart the
two programs may be, in units of EPS = 2**-23 (the spacing of float32 numbers at 1) relative to
the compared array, and checks two things (in float64):

1. the bulk: ||actual - desired|| <= U * EPS * ||desired|| (2-norms). The relative error of
   the norm does not grow with the number of elements: independent rounding errors add up
   like the values do, as a root of a sum of squares. A real bug (a dropped layer, a wrong
   sign, a 1e-3 relative error = 8389 EPS) fails it for any U used here.
2. every element: |actual - desired| <= OUTLIER * U * EPS * max|desired|. An element that
   rounded a few times worse than the others passes (such outliers are what broke the
   fixed tolerances); an element wrong by far more than rounding fails.

U depends on how deep the two programs differ, not on the machine; the constants below are the
ones the suite uses, each about ten times what was measured here (the docstrings say what).
`scale` replaces the array's own size where the exact result is zero (a gradient that
vanishes by symmetry is pure rounding noise of the terms that cancelled): the bulk bound is
then U * EPS * scale * sqrt(n), the element bound OUTLIER * U * EPS * scale.

Bit equality (np.testing.assert_array_equal) stays where the program is the same: resume,
determinism, a reshape.
"""

from __future__ import annotations

import numpy as np

EPS = 2.0**-23  # float32 machine epsilon: 1 + EPS is the next float32 after 1
OUTLIER = 16  # how many bulk tolerances one element may be off

# ulps for the kinds of comparison in the suite (measured on the machine that wrote them):
FORWARD = 32  # one forward pass, two programs (scan/unrolled, remat, mesh): measured <= 3
GRADIENT = 32  # gradients of one loss, two programs (remat policies): measured <= 3
# A few Adam steps on two programs: Adam divides each gradient by its running RMS, so an
# element whose gradient is mostly rounding noise moves by up to the learning rate either
# way. Measured: bulk 45, worst element 340 of the array's max (issue 30's machine: 345).
TRAINED = 256


def _as_float64(x) -> np.ndarray:
    return np.asarray(np.asarray(x), dtype=np.float64)


def close_report(actual, desired, *, ulps: float, scale: float | None = None) -> str | None:
    """Why `actual` is not within `ulps` float32 roundings of `desired` (None: it is)."""
    a, d = _as_float64(actual), _as_float64(desired)
    if a.shape != d.shape:
        return f"shapes differ: {a.shape} vs {d.shape}"
    finite = np.isfinite(d)
    if not np.array_equal(np.isfinite(a), finite) or not np.array_equal(
        a[~finite], d[~finite], equal_nan=True
    ):
        return "non-finite values differ"
    a, d = a[finite], d[finite]
    if d.size == 0:
        return None
    error = np.abs(a - d)
    norm = np.linalg.norm(d) if scale is None else scale * np.sqrt(d.size)
    peak = np.abs(d).max() if scale is None else scale
    bulk, element = ulps * EPS * norm, OUTLIER * ulps * EPS * peak
    problems = []
    if np.linalg.norm(error) > bulk:
        problems.append(
            f"bulk: |error| {np.linalg.norm(error):.3g} > {bulk:.3g} "
            f"({np.linalg.norm(error) / max(norm, 1e-300) / EPS:.1f} ulps of |desired| "
            f"{norm:.3g}, allowed {ulps})"
        )
    worst = int(np.argmax(error))
    if error[worst] > element:
        problems.append(
            f"element: {int(np.sum(error > element))} of {d.size} off by more than {element:.3g}, "
            f"worst {error[worst]:.3g} ({error[worst] / max(peak, 1e-300) / EPS:.1f} ulps of "
            f"max|desired| {peak:.3g}, allowed {OUTLIER * ulps})"
        )
    return "; ".join(problems) or None


def assert_close(actual, desired, *, ulps: float, scale: float | None = None, err_msg=""):
    """Raises AssertionError unless `actual` is within `ulps` float32 roundings of `desired`."""
    problem = close_report(actual, desired, ulps=ulps, scale=scale)
    if problem:
        raise AssertionError(f"{err_msg}: {problem}" if err_msg else problem)


def assert_trees_close(actual, desired, *, ulps: float, zero=lambda key: False, err_msg=""):
    """`assert_close` leaf by leaf over two pytrees (dicts of arrays, as `train_step.flatten`
    or JAX's trees give them). Leaves for which `zero(key)` holds are zero in exact arithmetic:
    they are compared at the scale of the whole tree (its largest value)."""
    import jax

    a_leaves = jax.tree_util.tree_flatten_with_path(actual)[0]
    d_leaves, d_def = jax.tree_util.tree_flatten_with_path(desired)
    assert jax.tree.structure(actual) == d_def, f"{err_msg}: the trees differ"
    peak = max(float(np.abs(_as_float64(x)).max(initial=0.0)) for _, x in d_leaves)
    for (path, a), (_, d) in zip(a_leaves, d_leaves, strict=True):
        key = jax.tree_util.keystr(path)
        scale = peak if zero(key) else None
        assert_close(a, d, ulps=ulps, scale=scale, err_msg=f"{err_msg} {key}".strip())
