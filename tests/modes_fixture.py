"""Hand-made evaluation records for the mixture tests (tests/test_modes_eval.py and
tests/test_modes_used.py): tiny `Records` whose true mixtures are known exactly."""

from __future__ import annotations

import numpy as np

from slapjax.evaluators.records import Records


def two_mode_records():
    """3 images x 1 task slot whose true mixture has two modes at x = -1 and x = +1 (ego)."""
    n = 3
    modes = np.zeros((n, 1, 3, 5))
    modes[:, 0, 0] = [0.5, -1.0, 0.0, 1.5, 0.1]
    modes[:, 0, 1] = [0.5, 1.0, 0.0, 1.5, 0.1]
    modes[:, 0, 2] = [0.0, 0.0, 0.0, 1.5, 1.0]  # padding: the moment-matched target
    meta = {
        "kitchen": np.array(["k/1"] * n),
        "take_name": np.array(["t"] * n),
        "position": np.zeros((n, 3)),
        "yaw": np.zeros(n),
        "heldout": np.array([True, True, False]),
        "task_seen": np.zeros((n, 1), bool),
        "task_mask": np.ones((n, 1), bool),
        "task_index": np.zeros((n, 1), np.int64),
        "target_mean": np.tile([0.0, 0.0, 1.5], (n, 1, 1)),
        "target_sigma": np.full((n, 1), np.sqrt(0.01 + 0.5)),
        "target_modes": modes,
        "target_mode_mask": np.array([[[True, True, False]]] * n),
    }
    return Records("unused", meta, {"tasks": [{"description": "x"}], "takes": []})
