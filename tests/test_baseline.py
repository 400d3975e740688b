"""CLIP-NN on hand-built embeddings and poses with known answers."""

import numpy as np
import pytest

from slapjax import baseline, geometry


def test_the_image_that_matches_the_text_is_the_best_frame():
    rng = np.random.default_rng(0)
    image_emb = rng.normal(size=(6, 8))
    image_take = np.array([0, 0, 0, 1, 1, 1])
    # Text 0 is image 2 scaled (cosine 1); text 1 is image 4; text 2 is image 2
    # too but belongs to take 1, so it must pick within take 1 only.
    text_emb = np.stack([3.0 * image_emb[2], 0.5 * image_emb[4], image_emb[2]])
    text_take = np.array([0, 1, 1])
    rows, sim = baseline.best_frames(image_emb, image_take, text_emb, text_take)
    assert rows[0] == 2 and rows[1] == 4
    assert sim[0] == pytest.approx(1.0) and sim[1] == pytest.approx(1.0)
    assert image_take[rows[2]] == 1 and sim[2] < 1.0


def test_a_take_without_images_is_named():
    with pytest.raises(baseline.BaselineError, match=r"take\(s\) \[5\]"):
        baseline.best_frames(np.eye(2), [0, 0], np.eye(2), [0, 5])


def test_sigma_is_the_mean_over_the_takes_tasks():
    tasks = [
        {"take_index": 0, "sigma": 0.1},
        {"take_index": 0, "sigma": 0.3},
        {"take_index": 2, "sigma": 0.5},
    ]
    sig = baseline.take_sigmas(tasks, 3)
    assert sig[0] == pytest.approx(0.2) and sig[2] == pytest.approx(0.5) and np.isnan(sig[1])


def test_prediction_is_the_best_viewer_in_the_query_frame():
    # Best frame's viewer at (2, 1, 1.6); the query stands at (1, 1, 1.6) facing +y.
    mu, sigma = baseline.predict_ego([2.0, 1.0, 1.6], 0.25, [1.0, 1.0, 1.6], np.pi / 2)
    # One metre along world +x is one metre to the query's right (-y in its frame).
    np.testing.assert_allclose(mu, [0.0, -1.0, 0.0], atol=1e-6)
    assert sigma == pytest.approx(0.25)
    # Broadcasts over query frames and agrees with the geometry module.
    origins = np.array([[0.0, 0.0, 1.5], [3.0, -1.0, 1.7]])
    yaws = np.array([0.3, -2.0])
    mu, sigma = baseline.predict_ego(np.array([2.0, 1.0, 1.6]), 0.25, origins, yaws)
    want = geometry.world_to_ego(np.array([2.0, 1.0, 1.6]), origins, yaws)
    np.testing.assert_allclose(mu, want, atol=1e-6)
    assert sigma.shape == (2,)


def test_load_clip_names_the_missing_checkpoint(tmp_path):
    with pytest.raises(baseline.BaselineError, match="config.clip.init is empty"):
        baseline.load_clip("")
    with pytest.raises(baseline.BaselineError, match="does not exist"):
        baseline.load_clip(str(tmp_path / "nope"))
