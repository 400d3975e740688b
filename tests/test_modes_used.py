"""The report counts the predicted modes that carry weight (issue 26): `modes_used`, a
histogram per cell of the number of modes of weight >= MIN_WEIGHT, and `second_mode_share`,
so that a mixture collapsed to one Gaussian cannot hide behind a lower MW2."""

import numpy as np
from modes_fixture import two_mode_records

from slapjax.evaluators import modes as mm
from slapjax.evaluators.methods import Prediction


def mixture(weights):
    """A K = 3 prediction for the three two-mode pairs with these weights [3, 3]."""
    w = np.asarray(weights, np.float64)[:, None]
    mu = np.tile([[[1.0, 0.0, 1.5], [-1.0, 0.0, 1.5], [0.0, 2.0, 1.5]]], (3, 1, 1, 1))
    mean = np.tile([0.0, 0.0, 1.5], (3, 1, 1))
    return Prediction(
        mean, np.full((3, 1), 0.7), weights=w, mode_mu=mu, mode_sigma=np.full((3, 1, 3), 0.1)
    )


def test_modes_used_is_a_histogram_of_modes_of_weight_at_least_min_weight():
    records = two_mode_records()
    one = Prediction(np.tile([0.0, 0.0, 1.5], (3, 1, 1)), np.full((3, 1), 0.1))
    # Pair 0: one mode carries everything; pair 1: two (0.2 counts); pair 2: three.
    k3 = mixture([[0.9, 0.05, 0.05], [0.6, 0.2, 0.2 - 1e-9], [0.4, 0.3, 0.3]])
    entry = mm.compare(records, {"slap": one, "slap_modes": k3}, np.ones(3, bool))
    multi = entry["multi_mode"]
    assert multi["all"]["slap_modes"]["modes_used"] == {"1": 1, "2": 1, "3": 1}
    assert multi["all"]["slap_modes"]["second_mode_share"] == 2 / 3
    # K = 1: one mode of weight 1 on every pair.
    assert multi["all"]["slap"]["modes_used"] == {"1": 3}
    assert multi["all"]["slap"]["second_mode_share"] == 0.0
    # Per cell: the cells' pairs add up to the three.
    total = {}
    for per in multi["cells"].values():
        for n, c in per["slap_modes"]["modes_used"].items():
            total[n] = total.get(n, 0) + c
        assert sum(per["slap_modes"]["modes_used"].values()) == per["slap_modes"]["pairs"]
    assert total == {"1": 1, "2": 1, "3": 1}
    assert set(multi["cell_tests"]) == set(multi["cells"])
    # The report's line.
    text = "\n".join(mm.markdown({"modes": {**entry, "runs": RUNS, "ground_truth": None}}))
    # The first cell holds pairs 0 and 1 (held-out images), the second pair 2; the third none.
    assert "| 1: 2 (0%) | 1: 1, 2: 1, 3: 0 (50%) |" in text
    assert "| 1: 1 (0%) | 1: 0, 2: 0, 3: 1 (100%) |" in text
    assert "| — | — |" in text


RUNS = {
    "slap": {"run": "a", "modes": 1, "label": "SLAP (K=1)"},
    "slap_modes": {"run": "b", "modes": 3, "label": "SLAP (K=3)"},
}


def test_more_modes_than_one_over_min_weight_can_leave_none():
    """K = 6 with uniform weights (1/6 < 0.2): zero modes count, and the histogram says so."""
    assert mm.modes_used(np.array([0, 0, 1]), 6) == {
        "0": 2,
        "1": 1,
        "2": 0,
        "3": 0,
        "4": 0,
        "5": 0,
        "6": 0,
    }
    assert mm.modes_used(np.array([1, 2]), 3) == {"1": 1, "2": 1, "3": 0}
