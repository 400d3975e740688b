"""Fusing views (slapjax.fusion): one view is the identity, views of one region from known poses
fuse to that region, the product of Gaussians matches a numerical product, mixtures merge, bad
poses are named, and Run and the torch predictor fuse alike (within 1e-4)."""

import os
import subprocess
import sys

import numpy as np
import pytest
from run_fixture import random_images

from slapjax import fusion, geometry
from slapjax.sim import motion

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PARITY = 1e-4  # torch against JAX, as the export tests
# float32 outputs of float64 arithmetic on metre-scale inputs: a few ulps of 10 m.
F32 = 1e-5


def camera(xyz, yaw, pitch=0.35, roll=0.0):
    """T_ref_cam [4, 4] of an upright camera (x right, y down, z forward)."""
    T = np.eye(4)
    T[:3, :3] = motion.camera_rotation(yaw, pitch, roll)
    T[:3, 3] = xyz
    return T


def seen_from(poses, points):
    """Reference-frame points [T, K, 3] in each camera's egocentric frame: [N, T, K, 3]."""
    origin, yaw = geometry.ego_frame(np.asarray(poses))
    return np.stack([geometry.world_to_ego(points, o, y) for o, y in zip(origin, yaw, strict=True)])


POSES = np.stack(
    [
        camera([1.0, 2.0, 1.6], 0.3),
        camera([1.2, 1.8, 1.55], 2.4, pitch=0.5, roll=0.05),
        camera([-0.5, 0.4, 1.7], -1.9, pitch=0.1),
    ]
)


def test_one_view_is_the_identity():
    rng = np.random.default_rng(0)
    mean = rng.normal(0, 2, (1, 3, 2, 3)).astype(np.float32)
    sigma = rng.uniform(0.05, 1.0, (1, 3, 2)).astype(np.float32)
    weight = rng.dirichlet([1, 1], (1, 3)).astype(np.float32)
    w, m, s = fusion.fuse(weight, mean, sigma, POSES[1:2])
    origin, yaw = geometry.ego_frame(POSES[1])
    want = geometry.ego_to_world(mean[0].astype(np.float64), origin, yaw).astype(np.float32)
    np.testing.assert_array_equal(m, want)  # the same program: exact
    np.testing.assert_array_equal(s, sigma[0])
    np.testing.assert_array_equal(w, weight[0])


def test_views_of_one_region_from_known_poses_fuse_to_that_region():
    region = np.array([[[2.5, 1.0, 0.05]], [[-1.0, 3.0, 0.0]]])  # [T = 2, K = 1, 3] reference
    sigma = np.array([0.2, 0.4])
    mean = seen_from(POSES, region)  # what each view answers, in its own frame
    assert np.abs(mean[0] - mean[1]).max() > 0.5  # the premise: the views differ
    n = len(POSES)
    w, m, s = fusion.fuse(
        np.ones((n, 2, 1)), mean, np.broadcast_to(sigma[None, :, None], (n, 2, 1)), POSES
    )
    assert m.shape == (2, 1, 3) and s.shape == (2, 1) and w.shape == (2, 1)
    np.testing.assert_allclose(m, region, atol=F32)
    # N equal precisions: sigma / sqrt(N).
    np.testing.assert_allclose(s[:, 0], sigma / np.sqrt(n), rtol=F32)
    np.testing.assert_array_equal(w, 1.0)


def test_product_of_gaussians_matches_the_numerical_product():
    """The fused mean and sigma are the moments of the normalised product of the densities,
    integrated on a grid (a different computation from the closed form)."""
    means = np.array([[0.3, -0.2], [1.1, 0.4], [0.6, 0.9]])
    sigmas = np.array([0.3, 0.5, 0.8])
    h = 0.005
    x, y = np.meshgrid(np.arange(-2, 3, h), np.arange(-2, 3, h))
    log_p = sum(
        -((x - a) ** 2 + (y - b) ** 2) / (2 * s**2) for (a, b), s in zip(means, sigmas, strict=True)
    )
    p = np.exp(log_p - log_p.max())
    p /= p.sum()
    num_mean = np.array([(p * x).sum(), (p * y).sum()])
    num_var = ((p * ((x - num_mean[0]) ** 2 + (y - num_mean[1]) ** 2)).sum()) / 2
    mean3 = np.concatenate([means, np.zeros((3, 1))], axis=1)
    m, s = fusion.product(mean3, sigmas)
    # The grid's error is O(h^2) in the moments: well under 1e-4 m here.
    np.testing.assert_allclose(m[:2], num_mean, atol=1e-4)
    assert s == pytest.approx(np.sqrt(num_var), abs=1e-4)
    # And two views in the textbook form.
    m2, s2 = fusion.product(mean3[:2], sigmas[:2])
    v1, v2 = sigmas[0] ** 2, sigmas[1] ** 2
    np.testing.assert_allclose(m2, (mean3[0] * v2 + mean3[1] * v1) / (v1 + v2), atol=1e-12)
    assert s2 == pytest.approx(np.sqrt(v1 * v2 / (v1 + v2)), rel=1e-12)


def test_a_confident_view_outweighs_a_doubtful_one():
    region = np.array([[[2.0, 2.0, 0.0]]])
    mean = seen_from(POSES[:2], region)
    mean[1, 0, 0, 0] += 3.0  # the second view is far off, but unsure of itself
    sigma = np.array([[[0.1]], [[2.0]]])
    _, m, _ = fusion.fuse(np.ones((2, 1, 1)), mean, sigma, POSES[:2])
    error = np.linalg.norm(m[0, 0, :2] - region[0, 0, :2])
    # The mean moves 3 m times the doubtful view's share of the precision, not 1.5 m.
    share = 2.0**-2 / (0.1**-2 + 2.0**-2)
    assert error == pytest.approx(3.0 * share, rel=1e-4) and error < 0.01


def test_mixtures_merge_every_views_modes_with_renormalised_weights():
    stations = np.array([[[1.0, 3.0, 0.0], [3.0, -1.0, 0.0]]])  # [T = 1, K = 2, 3]
    mean = seen_from(POSES[:2], stations)
    weight = np.array([[[0.9, 0.1]], [[0.4, 0.6]]])
    sigma = np.array([[[0.1, 0.2]], [[0.3, 0.4]]])
    w, m, s = fusion.fuse(weight, mean, sigma, POSES[:2])
    assert w.shape == (1, 4) and m.shape == (1, 4, 3) and s.shape == (1, 4)
    np.testing.assert_allclose(w[0], [0.45, 0.05, 0.2, 0.3], rtol=1e-6)
    assert w.sum() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(m[0], np.concatenate([stations[0], stations[0]]), atol=F32)
    np.testing.assert_allclose(s[0], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)


def test_turning_on_the_spot_keeps_the_centre_and_spreads_the_headings():
    poses = fusion.turn_poses(POSES[0], 4)
    np.testing.assert_array_equal(poses[0], POSES[0])
    origin, yaw = geometry.ego_frame(poses)
    np.testing.assert_allclose(origin, np.repeat(POSES[0][None, :3, 3], 4, 0), atol=1e-12)
    steps = geometry.wrap_angle(np.diff(yaw))
    np.testing.assert_allclose(steps, np.pi / 2, atol=1e-9)
    # The pitch is kept: the optical axis dips the same in every view.
    np.testing.assert_allclose(poses[:, 2, 2], POSES[0][2, 2], atol=1e-12)


def _facing(xy, target, height=1.6):
    """A camera at xy looking straight at target (ground plane)."""
    yaw = np.arctan2(target[1] - xy[1], target[0] - xy[0])
    return camera([xy[0], xy[1], height], yaw)


# Four views from one spot a quarter turn apart; the task's place is 2 m ahead of view 0.
SPOT = np.array([1.0, 1.0])
TASK = np.array([[[3.0, 1.0, 0.0]]])  # [T = 1, K = 1, 3] reference frame
TURN = fusion.turn_poses(_facing(SPOT, TASK[0, 0]), 4)


def test_in_view_fuses_only_the_views_that_see_their_answer():
    """View 0 sees the task and answers it; the other three face away and answer places
    in front of them (in their field of view), two of them far off, and one behind it."""
    mean = seen_from(TURN, TASK)
    sigma = np.full((4, 1, 1), 0.01)
    # View 1 (facing +y) answers 1.5 m to its right, out of its field of view; views 2 and 3
    # answer places ahead of themselves, 2 m off the truth.
    mean[1, 0, 0] = [0.0, -1.5, 0.0]
    mean[2, 0, 0] = [1.0, 0.2, 0.0]
    mean[3, 0, 0] = [-2.0, 0.0, 0.0]  # behind view 3
    assert fusion.in_view(mean)[:, 0, 0].tolist() == [True, False, True, False]
    _, m_all, _ = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN)
    _, m_in, s_in = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN, rule="in_view")
    # Only views 0 and 2 enter: their product (equal sigmas: the mean of the two).
    origin, yaw = geometry.ego_frame(TURN)
    ref = np.stack([geometry.ego_to_world(mean[i, 0, 0], origin[i], yaw[i]) for i in range(4)])
    np.testing.assert_allclose(m_in[0, 0], (ref[0] + ref[2]) / 2, atol=F32)
    np.testing.assert_allclose(m_all[0, 0], ref.mean(0), atol=F32)
    np.testing.assert_allclose(s_in[0, 0], 0.01 / np.sqrt(2), rtol=F32)


def test_a_prediction_at_the_viewer_counts_as_in_view():
    mean = np.array([[[[0.3, 0.3, 0.0]]], [[[-0.6, 0.0, 0.0]]]])  # beside / behind the viewer
    keep = fusion.in_view(mean)[:, 0, 0]
    assert keep.tolist() == [True, False]
    assert fusion.in_view(mean, near=0.7)[:, 0, 0].tolist() == [True, True]


def test_rules_fall_back_to_every_view_when_none_qualifies():
    mean = seen_from(TURN, TASK)
    mean[:, 0, 0] = [-1.0, 0.0, 0.0]  # every view answers 1 m behind itself: none in view
    sigma = np.array([[[0.1]], [[0.2]], [[0.3]], [[0.4]]])
    product = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN)
    for rule in ("in_view", "consensus"):  # the four answers are 1.4-2 m apart: none agree
        got = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN, rule=rule)
        for a, b in zip(got, product, strict=True):
            np.testing.assert_array_equal(a, b)  # the same program: exact


def test_consensus_keeps_the_views_that_agree():
    mean = seen_from(TURN, TASK)
    rng = np.random.default_rng(1)
    mean[:3, 0, 0, :2] += rng.uniform(-0.1, 0.1, (3, 2))  # three views agree within 0.3 m
    mean[3, 0, 0] = [0.5, 0.0, 0.0]  # the fourth is 2.5 m off, sure of itself
    sigma = np.array([[[0.2]], [[0.2]], [[0.2]], [[0.01]]])
    keep = fusion.consensus(fusion.to_reference(mean, *fusion.ego_poses(TURN)), np.ones((4, 1, 1)))
    assert keep[:, 0, 0].tolist() == [True, True, True, False]
    _, m, _ = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN, rule="consensus")
    assert np.linalg.norm(m[0, 0, :2] - TASK[0, 0, :2]) < 0.1
    _, m_all, _ = fusion.fuse(np.ones((4, 1, 1)), mean, sigma, TURN)
    assert np.linalg.norm(m_all[0, 0, :2] - TASK[0, 0, :2]) > 2.0  # the product trusts it


def test_in_view_drops_a_mixtures_modes_out_of_view_and_renormalises():
    stations = np.array([[[3.0, 1.0, 0.0], [1.0, -2.0, 0.0]]])  # ahead of view 0; of view 3
    mean = seen_from(TURN[[0, 3]], stations)
    weight = np.array([[[0.6, 0.4]], [[0.5, 0.5]]])
    sigma = np.full((2, 1, 2), 0.1)
    keep = fusion.in_view(mean)[:, 0]
    assert keep.tolist() == [[True, False], [False, True]]
    w, m, _ = fusion.fuse(weight, mean, sigma, TURN[[0, 3]], rule="in_view")
    np.testing.assert_allclose(w[0], [0.6 / 1.1, 0.0, 0.0, 0.5 / 1.1], rtol=1e-6)
    np.testing.assert_allclose(m[0], np.concatenate([stations[0], stations[0]]), atol=F32)


def test_familiar_fuses_the_most_familiar_view_and_needs_a_confidence():
    mean = seen_from(TURN, TASK)
    mean[[0, 1, 3], 0, 0] = [[1.0, 1.0, 0.0], [0.5, -1.0, 0.0], [2.0, 0.0, 0.0]]  # all wrong
    sigma = np.full((4, 1, 1), 0.01)
    ones = np.ones((4, 1, 1))
    conf = [0.9, 0.8, 0.95, 0.7]
    _, m, s = fusion.fuse(ones, mean, sigma, TURN, rule="familiar", confidence=conf)
    np.testing.assert_allclose(m[0, 0], TASK[0, 0], atol=F32)  # view 2 alone: the truth
    np.testing.assert_allclose(s[0, 0], 0.01, rtol=F32)
    # A margin lets the near-best views in too: views 0 and 2, their product.
    _, m2, _ = fusion.fuse(ones, mean, sigma, TURN, rule="familiar", confidence=conf, margin=0.06)
    origin, yaw = geometry.ego_frame(TURN)
    ref = [geometry.ego_to_world(mean[i, 0, 0], origin[i], yaw[i]) for i in (0, 2)]
    np.testing.assert_allclose(m2[0, 0], (ref[0] + ref[1]) / 2, atol=F32)
    with pytest.raises(ValueError, match="needs a confidence per view"):
        fusion.fuse(ones, mean, sigma, TURN, rule="familiar")
    with pytest.raises(ValueError, match="confidence must be 4 finite numbers"):
        fusion.fuse(ones, mean, sigma, TURN, rule="familiar", confidence=[1.0, 2.0])


def test_familiarity_is_the_best_cosine_to_the_reference():
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(5000, 8))  # more than one chunk
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    views = np.stack([ref[4321], -ref[17], rng.normal(size=8)])
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    got = fusion.familiarity(views, ref)
    want = (views @ ref.T).max(1)  # one product, not chunked
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got[0] == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match=r"must be \[N, D\], \[M, D\]"):
        fusion.familiarity(views, ref[:, :4])


def test_the_default_rule_is_the_product_and_unknown_rules_are_named():
    mean = seen_from(POSES, np.array([[[2.5, 1.0, 0.05]]]))
    sigma = np.array([[[0.1]], [[0.2]], [[0.3]]])
    a = fusion.fuse(np.ones((3, 1, 1)), mean, sigma, POSES)
    b = fusion.fuse(np.ones((3, 1, 1)), mean, sigma, POSES, rule="product")
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="fusion rule must be one of product, in_view"):
        fusion.fuse(np.ones((3, 1, 1)), mean, sigma, POSES, rule="best")


@pytest.mark.parametrize(
    "poses, message",
    [
        (np.eye(4), r"poses must be \[N, 4, 4\]"),
        (np.stack([np.eye(4)] * 2), r"2 poses for 3 views"),
        (np.stack([np.eye(4) * 2] * 3), r"poses\[0\]: its 3x3 part is not a rotation"),
        (np.stack([np.eye(4), np.eye(4), np.full((4, 4), np.nan)]), r"poses\[2\] is not finite"),
    ],
)
def test_bad_poses_are_named(poses, message):
    with pytest.raises(ValueError, match=message):
        fusion.fuse(np.ones((3, 1, 1)), np.zeros((3, 1, 1, 3)), np.ones((3, 1, 1)), poses)


def test_fusion_needs_neither_jax_nor_scipy():
    code = (
        "import sys\n"
        "for name in ('jax', 'jaxlib', 'flax', 'scipy'):\n"
        "    sys.modules[name] = None\n"
        "import numpy as np\n"
        "from slapjax import fusion\n"
        "w, m, s = fusion.fuse(np.ones((2, 1, 1)), np.zeros((2, 1, 1, 3)), np.ones((2, 1, 1)),\n"
        "                      np.stack([np.eye(4)] * 2))\n"
        "assert s.shape == (1, 1)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]


@pytest.fixture(scope="module")
def run(smoke_run):
    """The session's one-step smoke run and its export (tests/conftest.py)."""
    return smoke_run


def test_run_and_torch_predictor_fuse_alike(run):
    from slapjax.export import torch_predictor as tp
    from slapjax.run import Run

    jax_run = Run.from_workdir(str(run["workdir"]))
    predictor = tp.SlapPredictor.from_export(run["export"])
    images = random_images(run, 3, seed=7)
    tasks = ["turn on the stove", "wash the dishes"]
    w, m, s = jax_run.predict_fused(images, POSES, tasks)
    tw, tm, ts = predictor.predict_fused(images, POSES, tasks)
    assert m.shape == (2, 1, 3) and tuple(tm.shape) == (2, 1, 3)
    np.testing.assert_allclose(tm.numpy(), m, atol=PARITY)
    np.testing.assert_allclose(ts.numpy(), s, atol=PARITY)
    np.testing.assert_array_equal(tw.numpy(), w)
    # Fused by hand from predict's regions: Run's method is that product.
    mu, sigma = jax_run.predict(images, tasks)
    origin, yaw = geometry.ego_frame(POSES)
    ref = np.stack([geometry.ego_to_world(mu[i], origin[i], yaw[i]) for i in range(3)])
    want_m, want_s = fusion.product(ref, sigma)
    np.testing.assert_allclose(m[:, 0], want_m, atol=F32)
    np.testing.assert_allclose(s[:, 0], want_s, rtol=F32)
    # Every rule picks the same views on both sides (familiar: by the caller's confidence).
    confidence = np.array([0.2, 0.9, 0.5])
    for rule in fusion.RULES:
        w, m, s = jax_run.predict_fused(images, POSES, tasks, rule=rule, confidence=confidence)
        tw, tm, ts = predictor.predict_fused(images, POSES, tasks, rule=rule, confidence=confidence)
        np.testing.assert_allclose(tm.numpy(), m, atol=PARITY, err_msg=rule)
        np.testing.assert_allclose(ts.numpy(), s, atol=PARITY, err_msg=rule)
        np.testing.assert_array_equal(tw.numpy(), w, err_msg=rule)


def test_familiarity_of_a_run_scores_its_training_images_highest(run):
    """navigation.familiar.Familiarity embeds the run's training images (its kitchens, outside
    the held-out blocks): a training image scores 1 (it is in the reference), noise less."""
    from slapjax import input_pipeline
    from slapjax.evaluators.records import Records
    from slapjax.navigation.familiar import Familiarity
    from slapjax.run import Run
    from slapjax.selection import Selection

    jax_run = Run.from_workdir(str(run["workdir"]))
    score = Familiarity(jax_run)
    records = Records.load(jax_run.config.data.dir)
    train = records.selected(Selection.from_config(jax_run.config))
    train &= ~np.asarray(records.meta["heldout"], bool)
    assert score.reference.shape == (int(train.sum()), jax_run.clip_config.projection_dim)
    loader = input_pipeline.make_eval_loader(jax_run.config.data.dir, batch_size=8, heldout=False)
    batch = next(iter(loader))
    rows = np.asarray(batch["example_index"])
    ok = np.asarray(batch["valid"], bool) & train[rows]
    assert ok.any()
    images = np.asarray(batch["image"])[ok][:2]
    noise = random_images(run, 2, seed=3)
    got = score(np.concatenate([images, noise]))
    np.testing.assert_allclose(got[:2], 1.0, atol=1e-4)  # float32 cosine of unit vectors
    assert np.all(got[2:] < got[:2].min())
