"""A heading per task region (issue 29), model side: `model.heading` off is the paper's head
bit for bit; on, a Dense of its own answers (cos, sin, kappa) per region (per mode for K > 1)
and leaves the regions as they are; the von Mises loss is scipy's log-density, finite at
kappa -> 0 and at large kappa, and off (or on a head without a heading) the loss and its
gradients are today's bit for bit."""

import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import scipy.stats
import tolerances
from test_modes_model import ReferenceHead, embeddings, mode_batch

from slapjax import checkpoints, model, regions, train_step
from slapjax import config as cfg


def heading_batch(rng, b=3, t=4, k_max=3, modes=True):
    """Targets with a heading on most pairs (kappa 0 on the rest: none, as padding is)."""
    batch = mode_batch(rng, b, t, k_max)
    if not modes:
        del batch["target_modes"], batch["target_mode_mask"]
    heading = np.stack(
        [rng.uniform(-np.pi, np.pi, (b, t)), rng.uniform(0.5, 40.0, (b, t))], -1
    ).astype(np.float32)
    heading[0, 1] = 0.0  # no heading on this pair
    batch["target_heading"] = heading
    mode_heading = np.stack(
        [rng.uniform(-np.pi, np.pi, (b, t, k_max)), rng.uniform(0.5, 40.0, (b, t, k_max))], -1
    ).astype(np.float32)
    batch["target_mode_heading"] = mode_heading
    return batch


# --- the head ------------------------------------------------------------------------------


def test_heading_off_is_the_papers_head_and_the_default():
    e_v, e_l = embeddings()
    new, old = model.AffordanceHead(width=32, heading=False), ReferenceHead(width=32)
    p_new = new.init(jax.random.key(5), e_v, e_l)["params"]
    p_old = old.init(jax.random.key(5), e_v, e_l)["params"]
    assert jax.tree.structure(p_new) == jax.tree.structure(p_old)
    for a, b in zip(jax.tree.leaves(p_new), jax.tree.leaves(p_old), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(
        new.apply({"params": p_new}, e_v, e_l), old.apply({"params": p_old}, e_v, e_l), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="this head has no heading"):
        new.apply({"params": p_new}, e_v, e_l, with_heading=True)
    config = cfg.load_experiment("smoke")
    assert config.model.heading is False and not model.head_from_config(config).heading
    # A run folder's config without the fields: no heading, and it resumes unchanged.
    old_config = config.to_dict()
    del old_config["model"]["heading"], old_config["model"]["heading_weight"]
    assert not model.config_heading(ml_collections.ConfigDict(old_config))


def test_a_run_folder_written_before_headings_resumes(tmp_path):
    old = json.loads(json.dumps(cfg.load_experiment("smoke").to_dict()))
    del old["model"]["heading"], old["model"]["heading_weight"]
    (tmp_path / checkpoints.CONFIG).write_text(json.dumps(old))
    assert checkpoints.config_changes(cfg.load_experiment("smoke"), tmp_path) == {}
    on = cfg.load_experiment("smoke", None, ["model.heading=true"])
    with pytest.raises(checkpoints.RunError, match=r"model\.heading \(absent\) -> true"):
        checkpoints.config_changes(on, tmp_path)


@pytest.mark.parametrize("modes", [1, 3])
def test_heading_on_adds_its_own_dense_and_leaves_the_regions(modes):
    e_v, e_l = embeddings(b=2, t=5)
    plain = model.AffordanceHead(width=32, depth=3, modes=modes)
    head = model.AffordanceHead(width=32, depth=3, modes=modes, heading=True)
    p_plain = plain.init(jax.random.key(2), e_v, e_l)["params"]
    params = head.init(jax.random.key(2), e_v, e_l)["params"]
    assert set(params) == set(p_plain) | {"heading"}
    assert params["heading"]["kernel"].shape == (32, 3 * modes)
    # The shared layers initialise as without the heading, and answer the same regions.
    for name in p_plain:
        jax.tree.map(np.testing.assert_array_equal, params[name], p_plain[name])
    regions_only = head.apply({"params": params}, e_v, e_l)
    outputs, heading = head.apply({"params": params}, e_v, e_l, with_heading=True)
    for a, b, c in zip(
        regions_only, outputs, plain.apply({"params": p_plain}, e_v, e_l), strict=True
    ):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    shape = (2, 5, 3) if modes == 1 else (2, 5, modes, 3)
    assert heading.shape == shape and heading.dtype == jnp.float32
    h = np.asarray(heading, np.float64)
    np.testing.assert_allclose(np.hypot(h[..., 0], h[..., 1]), 1.0, rtol=4 * tolerances.EPS)
    assert np.all(h[..., 2] >= 0)
    mean, kappa = model.heading_angles(np.asarray(heading))
    np.testing.assert_allclose(np.cos(mean), h[..., 0], atol=8 * tolerances.EPS)
    np.testing.assert_array_equal(kappa, np.asarray(heading)[..., 2])


def test_heading_in_the_config_is_validated():
    with pytest.raises(cfg.ConfigError, match="model.heading_weight"):
        cfg.load_experiment("smoke", None, ["model.heading_weight=-1"])
    config = cfg.load_experiment("smoke", None, ["model.heading=true"])
    assert model.head_from_config(config).heading


# --- the loss ------------------------------------------------------------------------------


def test_von_mises_log_density_is_scipys():
    rng = np.random.default_rng(0)
    kappa = np.array([0.0, 1e-6, 1e-3, 0.5, 1.0, 7.0, 50.0, 300.0, 1e4], np.float32)
    theta = rng.uniform(-np.pi, np.pi, (kappa.size, 7)).astype(np.float32)
    mean = rng.uniform(-np.pi, np.pi, (kappa.size, 1)).astype(np.float32)
    direction = np.stack([np.cos(mean), np.sin(mean)], -1).astype(np.float32)
    got = np.asarray(
        train_step.von_mises_log_density(jnp.asarray(direction), kappa[:, None], theta),
        np.float64,
    )
    want = scipy.stats.vonmises.logpdf(
        theta.astype(np.float64), kappa[:, None].astype(np.float64), loc=mean.astype(np.float64)
    )
    # float32 rounds kappa cos(theta - mean) and kappa itself: a few EPS of kappa + |log p|.
    bound = 16 * tolerances.EPS * (kappa[:, None] + np.abs(want) + 1.0)
    assert np.all(np.abs(got - want) <= bound), np.max(np.abs(got - want) / bound)
    assert np.all(np.isfinite(got))


@pytest.mark.parametrize("raw_kappa", [-60.0, -20.0, 0.0, 30.0, 1e4, 1e6])
def test_heading_gradients_are_finite_at_small_and_large_kappa(raw_kappa):
    """kappa = softplus(raw) from ~1e-26 (raw -60) to 1e6, and a raw direction of (0, 0)."""
    target = jnp.asarray([[0.3, 5.0], [-3.0, 80.0], [3.1, 0.7]], jnp.float32)

    def nll(raw):
        nll, has = train_step.heading_nll(model.heading_outputs(raw), target)
        return jnp.sum(jnp.where(has, nll, 0.0))

    for direction in ([1.0, 2.0], [0.0, 0.0], [-1e-3, 1e-4]):
        raw = jnp.asarray([[*direction, raw_kappa]] * 3, jnp.float32)
        value, grad = jax.value_and_grad(nll)(raw)
        assert np.isfinite(value) and np.all(np.isfinite(np.asarray(grad))), (direction, grad)


def reference_pair_loss(outputs, batch):
    """The K = 1 loss as it is without headings (mean d_F over the valid pairs)."""
    mu, sigma = outputs
    d = regions.frechet_distance(mu, sigma, batch["target_mean"], batch["target_sigma"])
    m = batch["pair_mask"].astype(jnp.float32)
    return jnp.sum(d * m) / jnp.maximum(jnp.sum(m), 1.0)


def test_heading_off_loss_and_gradients_are_todays_bit_for_bit():
    """A head without a heading, whatever the weight and whether the batch has headings."""
    rng = np.random.default_rng(1)
    e_v, e_l = embeddings(b=3, t=4)
    batch = heading_batch(rng, modes=False)
    head = model.AffordanceHead(width=32, depth=3)
    params = head.init(jax.random.key(1), e_v, e_l)["params"]

    def new(p, weight):
        outputs, heading = train_step.apply_head(head, p, e_v, e_l, weight)
        assert heading is None
        return train_step.pair_loss(outputs, batch, 1, 1.0, 0.0, heading, weight)[0]

    def old(p):
        return reference_pair_loss(head.apply({"params": p}, e_v, e_l), batch)

    want, want_grad = jax.jit(jax.value_and_grad(old))(params)
    for weight in (0.0, 0.1, 1.0):
        got, got_grad = jax.jit(jax.value_and_grad(new), static_argnums=1)(params, weight)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), got_grad, want_grad)


def test_heading_loss_is_the_weighted_von_mises_nll_on_pairs_with_a_heading():
    rng = np.random.default_rng(2)
    e_v, e_l = embeddings(b=3, t=4)
    batch = heading_batch(rng, modes=False)
    head = model.AffordanceHead(width=32, depth=3, heading=True)
    params = head.init(jax.random.key(1), e_v, e_l)["params"]
    outputs, heading = train_step.apply_head(head, params, e_v, e_l, 0.5)
    got = float(train_step.pair_loss(outputs, batch, 1, 0.0, 1.0, heading, 0.5)[0])
    h = np.asarray(heading, np.float64)
    mean, kappa = np.arctan2(h[..., 1], h[..., 0]), h[..., 2]
    t = batch["target_heading"].astype(np.float64)
    nll = -scipy.stats.vonmises.logpdf(t[..., 0], kappa, loc=mean)
    nll = np.where(t[..., 1] > 0, nll, 0.0)
    d = np.asarray(regions.frechet_distance(*outputs, batch["target_mean"], batch["target_sigma"]))
    m = batch["pair_mask"]
    want = float(((d + 0.5 * nll) * m).sum() / m.sum())
    assert abs(got - want) <= 64 * tolerances.EPS * (abs(want) + 1.0)
    # A dataset without headings is refused with a clear message.
    bare = {k: v for k, v in batch.items() if k not in train_step.HEADING_FIELDS}
    with pytest.raises(train_step.TrainingError, match="no target_heading"):
        train_step.pair_loss(outputs, bare, 1, 0.0, 1.0, heading, 0.5)


def test_mixture_heading_follows_the_assignment():
    """K = 3: each true mode is scored under the heading of the component its region is
    matched to (the components are the target modes, permuted), weighted by the mode's
    share among the modes with a heading."""
    rng = np.random.default_rng(3)
    batch = heading_batch(rng, b=2, t=3)
    k = 3
    modes, mask = batch["target_modes"], batch["target_mode_mask"]
    perm = np.array([2, 0, 1])  # component c holds target mode perm[c]
    mu = modes[..., perm, 1:4].copy()
    sigma = modes[..., perm, 4].copy()
    # The padding modes sit far apart, so that the matching is the permutation.
    mu = mu + 100.0 * (~mask[..., perm])[..., None] * np.arange(1, k + 1)[:, None]
    logits = np.zeros(mu.shape[:-1], np.float32)
    heading_angle = rng.uniform(-np.pi, np.pi, mu.shape[:-1])
    heading_kappa = rng.uniform(0.1, 20.0, mu.shape[:-1])
    heading = np.stack([np.cos(heading_angle), np.sin(heading_angle), heading_kappa], -1).astype(
        np.float32
    )
    batch["target_mode_heading"][0, 0, 0, 1] = 0.0  # one mode without a heading
    outputs = (jnp.asarray(logits), jnp.asarray(mu, jnp.float32), jnp.asarray(sigma))
    got = np.asarray(train_step.heading_term(outputs, jnp.asarray(heading), batch, k))
    inverse = np.argsort(perm)  # target mode j is held by component inverse[j]
    target = batch["target_mode_heading"].astype(np.float64)
    nll = -scipy.stats.vonmises.logpdf(
        target[..., 0], heading_kappa[..., inverse], loc=heading_angle[..., inverse]
    )
    share = np.where(mask & (target[..., 1] > 0), modes[..., 0], 0.0)
    want = (share * nll).sum(-1) / np.where(share.sum(-1) > 0, share.sum(-1), 1.0)
    real = batch["pair_mask"]
    bound = 64 * tolerances.EPS * (np.abs(want) + 20.0)
    assert np.all(np.abs(got - want)[real] <= bound[real]), np.abs(got - want)
