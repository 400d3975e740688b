"""A heading per task region (issue 29), the run and the report: `Run.predict_heading` and
`pairs_heading` answer the head's heading, a run without one refuses clearly, and the report's
`heading` section scores angular errors, the paired test and the arcs' calibration."""

import numpy as np
import pytest
import scipy.stats
from run_fixture import tiny_run

from slapjax import model
from slapjax.evaluators import heading as heading_eval
from slapjax.evaluators import report
from slapjax.run import RunError


@pytest.mark.parametrize("modes", [1, 3])
def test_a_run_with_a_heading_answers_it(modes):
    run = tiny_run("model.heading=true", f"model.modes={modes}")
    images = np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    texts = ["open the fridge", "wash the dishes", "turn on the stove"]
    mean, kappa = run.predict_heading(images, texts)
    shape = (2, 3) if modes == 1 else (2, 3, modes)
    assert mean.shape == shape and kappa.shape == shape
    assert np.all(np.abs(mean) <= np.pi) and np.all(kappa >= 0)
    # The same as the head's own heading on the embeddings, and as `pairs_heading`.
    e_v = np.asarray(
        model.image_embeddings(run.params["clip"], run.clip_config, images), np.float32
    )
    e_l = run.text_embeddings(texts)
    grid = np.broadcast_to(e_l[None], (2, *e_l.shape))
    _, want = run.head.apply({"params": run.params["head"]}, e_v, grid, with_heading=True)
    want_mean, want_kappa = model.heading_angles(np.asarray(want))
    np.testing.assert_allclose(mean, want_mean, atol=1e-5)
    np.testing.assert_allclose(kappa, want_kappa, rtol=1e-5, atol=1e-6)
    b, t = np.meshgrid(np.arange(2), np.arange(3), indexing="ij")
    pairs = run.pairs_heading(e_v[b.ravel()], e_l[t.ravel()])
    assert pairs.shape == (6, 3) if modes == 1 else (6, modes, 3)
    np.testing.assert_allclose(pairs.reshape(np.asarray(want).shape), want, atol=1e-5)
    # The regions are the run's without the heading.
    plain = tiny_run(f"model.modes={modes}")
    np.testing.assert_array_equal(run.predict(images, texts)[0], plain.predict(images, texts)[0])


def test_a_run_without_a_heading_says_so():
    run = tiny_run()
    assert not run.heading
    images = np.zeros((1, 32, 32, 3), np.uint8)
    with pytest.raises(RunError, match="no heading .*model.heading=true"):
        run.predict_heading(images, ["open the fridge"])


def test_central_probability_is_the_arc_that_holds_the_heading():
    rng = np.random.default_rng(0)
    for kappa in (0.0, 0.5, 4.0, 60.0, 2000.0):
        draws = (
            scipy.stats.vonmises.rvs(kappa, size=20000, random_state=rng)
            if kappa
            else (rng.uniform(-np.pi, np.pi, 20000))
        )
        c = heading_eval.central_probability(draws, np.full(draws.shape, kappa))
        # Headings drawn from the predicted distribution fill its arcs as they say.
        for p in (0.5, 0.9):
            share = np.mean(c <= p)
            assert abs(share - p) < 4 * np.sqrt(p * (1 - p) / draws.size), (kappa, p, share)
    assert heading_eval.angular_error_deg(np.pi - 0.01, -np.pi + 0.01) == pytest.approx(
        np.degrees(0.02)
    )


class FakeRecords:
    def __init__(self, n, t, rng):
        self.meta = {
            "heldout": np.arange(n) % 2 == 0,
            "task_seen": np.tile(np.arange(t) % 3 != 0, (n, 1)),
            "task_mask": np.ones((n, t), bool),
            "still": np.ones(n, bool),
            "task_index": np.tile(np.arange(t), (n, 1)),
        }


def test_heading_report_errors_tests_and_calibration():
    """SLAP right to a few degrees with a kappa that says so, CLIP-NN off by 40 degrees."""
    rng = np.random.default_rng(3)
    n, t = 40, 9
    records = FakeRecords(n, t, rng)
    true = rng.uniform(-np.pi, np.pi, (n, t))
    kappa_true = np.full((n, t), 20.0)
    kappa_true[0, 0] = 0.0  # no heading on this pair
    truth = np.stack([true, kappa_true], -1)
    kappa = np.full((n, t), 100.0)
    slap = true + scipy.stats.vonmises.rvs(100.0, size=(n, t), random_state=rng)
    clip = true + np.radians(40.0) * rng.choice([-1, 1], (n, t))
    entry = heading_eval.heading_report(
        records, np.ones(n, bool), truth, {"slap": slap, "clip_nn": clip}, kappa
    )
    cell = entry["cells"]["unseen_image_seen_task"]
    want = np.degrees(np.abs(slap - true))[
        (records.meta["heldout"][:, None]) & (np.arange(t) % 3 != 0) & (kappa_true > 0)
    ]
    assert cell["slap"]["n"] == want.size
    assert cell["slap"]["median_deg"] == pytest.approx(np.median(want))
    assert cell["slap"]["within_30"] == 1.0 and cell["clip_nn"]["within_30"] == 0.0
    assert cell["clip_nn"]["median_deg"] == pytest.approx(40.0)
    test = entry["tests"]["unseen_image_seen_task"]
    assert test["mean_a"] < test["mean_b"] and test["p"] < 0.01
    cal = entry["calibration"]["unseen_image_seen_task"]
    assert abs(cal["inside_50"] - 0.5) < 0.15 and abs(cal["inside_90"] - 0.9) < 0.08
    # The report's markdown renders the section, and a run without a heading gives its reason.
    r = report.jsonable({"heading": {**entry, "methods": ["slap", "clip_nn"]}})
    text = "\n".join(heading_eval.markdown(r))
    assert "Which way to face" in text and "in 90% arc" in text
    assert "heading" in report.SECTION_NAMES
    reason = heading_eval.markdown({"heading": {"reason": "the run has no heading"}})
    assert "Not evaluated: the run has no heading." in reason
