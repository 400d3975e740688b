"""Mixture regions in the model (issue 16): the K = 1 head is today's, a K = 3 head answers
weighted modes, its loss is MW2 to the target mixture, and K = 3 runs train, load and resume."""

import functools
import json
import os
import shutil

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import run_fixture

from slapjax import checkpoints, input_pipeline, model, regions, train, train_step
from slapjax import config as cfg
from slapjax.run import Run


class ReferenceHead(nn.Module):
    """`model.AffordanceHead` as it was before mixtures (float32), copied verbatim."""

    width: int = 512
    depth: int = 4
    sigma_min: float = 0.01

    @nn.compact
    def __call__(self, e_v, e_l):
        dense = functools.partial(nn.Dense, dtype=None, param_dtype=jnp.float32)
        norm = functools.partial(
            nn.LayerNorm, epsilon=model.HEAD_LAYER_NORM_EPS, dtype=None, param_dtype=jnp.float32
        )
        h_v = dense(self.width, name="in_image")(e_v)
        h_l = dense(self.width, use_bias=False, name="in_text")(e_l)
        h = h_v[:, None, :] + h_l
        h = nn.gelu(norm(name="norm_0")(h))
        for i in range(1, self.depth - 1):
            h = dense(self.width, name=f"dense_{i}")(h)
            h = nn.gelu(norm(name=f"norm_{i}")(h))
        out = dense(4, name="out")(h).astype(jnp.float32)
        mu = out[..., :3]
        sigma = nn.softplus(out[..., 3]) + self.sigma_min
        return mu, sigma


def embeddings(b=3, t=4, d=16, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(b, d)).astype(np.float32), rng.normal(size=(b, t, d)).astype(np.float32)


def mode_batch(rng, b=3, t=4, k_max=3):
    """A batch of targets with 1-3 real modes per pair (padding as the builder writes it)."""
    mean = rng.normal(size=(b, t, 3)).astype(np.float32)
    sigma = rng.uniform(0.1, 0.6, (b, t)).astype(np.float32)
    n = rng.integers(1, k_max + 1, (b, t))
    mask = np.arange(k_max) < n[..., None]
    weights = np.where(mask, rng.uniform(0.2, 1.0, (b, t, k_max)), 0.0)
    weights /= weights.sum(-1, keepdims=True)
    modes = np.zeros((b, t, k_max, 5), np.float32)
    modes[..., 0] = weights
    modes[..., 1:4] = np.where(mask[..., None], rng.normal(size=(b, t, k_max, 3)), mean[:, :, None])
    modes[..., 4] = np.where(mask, rng.uniform(0.05, 0.5, (b, t, k_max)), sigma[..., None])
    pair_mask = rng.uniform(size=(b, t)) < 0.7
    pair_mask[0, 0] = True
    # A padding task slot: every mode weight 0, mean 0, sigma 1.
    modes[-1, -1] = [0.0, 0.0, 0.0, 0.0, 1.0]
    mask[-1, -1] = False
    pair_mask[-1, -1] = False
    return {
        "target_mean": mean,
        "target_sigma": sigma,
        "target_modes": modes,
        "target_mode_mask": mask,
        "pair_mask": pair_mask,
    }


# --- the head ------------------------------------------------------------------------------


def test_one_mode_is_todays_head_parameters_and_outputs():
    e_v, e_l = embeddings()
    new, old = model.AffordanceHead(width=32, depth=4), ReferenceHead(width=32, depth=4)
    assert new.modes == 1
    p_new = new.init(jax.random.key(3), e_v, e_l)["params"]
    p_old = old.init(jax.random.key(3), e_v, e_l)["params"]
    assert jax.tree.structure(p_new) == jax.tree.structure(p_old)
    for a, b in zip(jax.tree.leaves(p_new), jax.tree.leaves(p_old), strict=True):
        np.testing.assert_array_equal(a, b)
    out_new, out_old = (
        new.apply({"params": p_new}, e_v, e_l),
        old.apply({"params": p_old}, e_v, e_l),
    )
    assert len(out_new) == 2
    for a, b in zip(out_new, out_old, strict=True):
        np.testing.assert_array_equal(a, b)
    # The config's default is one mode, and so is a run folder's config without the field.
    config = cfg.load_experiment("smoke")
    assert config.model.modes == 1 and model.head_from_config(config).modes == 1
    old_config = config.to_dict()
    del old_config["model"]["modes"]
    assert model.config_modes(ml_collections.ConfigDict(old_config)) == 1


def test_a_run_folder_written_before_modes_resumes_as_one_mode(tmp_path):
    old = json.loads(json.dumps(cfg.load_experiment("smoke").to_dict()))
    del old["model"]["modes"]
    (tmp_path / checkpoints.CONFIG).write_text(json.dumps(old))
    assert checkpoints.config_changes(cfg.load_experiment("smoke"), tmp_path) == {}
    with pytest.raises(checkpoints.RunError, match=r"model\.modes \(absent\) -> 3"):
        checkpoints.config_changes(cfg.load_experiment("smoke", None, ["model.modes=3"]), tmp_path)


def test_three_modes_shapes_parameters_and_weights():
    e_v, e_l = embeddings(b=2, t=5)
    head = model.AffordanceHead(width=32, depth=3, modes=3)
    params = head.init(jax.random.key(0), e_v, e_l)["params"]
    one = model.AffordanceHead(width=32, depth=3).init(jax.random.key(0), e_v, e_l)["params"]
    assert set(params) == set(one)  # the same layer names; only `out` is wider
    assert params["out"]["kernel"].shape == (32, 15) and params["out"]["bias"].shape == (15,)
    logits, mu, sigma = head.apply({"params": params}, e_v, e_l)
    assert logits.shape == (2, 5, 3) and mu.shape == (2, 5, 3, 3) and sigma.shape == (2, 5, 3)
    assert np.all(np.asarray(sigma) >= 0.01)
    w, mu_m, sigma_m = model.mixture_outputs((logits, mu, sigma), 3)
    np.testing.assert_allclose(np.asarray(w).sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(w, jax.nn.softmax(logits, axis=-1))
    # K = 1 through mixture_outputs: weight 1 on a length-1 mode axis.
    w1, mu1, s1 = model.mixture_outputs((mu[..., 0, :], sigma[..., 0]), 1)
    assert w1.shape == (2, 5, 1) and mu1.shape == (2, 5, 1, 3) and s1.shape == (2, 5, 1)
    np.testing.assert_array_equal(w1, 1.0)
    with pytest.raises(ValueError, match="modes must be an int >= 1, got 0"):
        model.AffordanceHead(width=8, modes=0).init(jax.random.key(0), e_v, e_l)


def test_moment_matched_region_of_a_mixture():
    w = np.array([0.25, 0.75])
    mu = np.array([[0.0, 0.0, 1.5], [2.0, 0.0, 1.7]])
    sigma = np.array([0.1, 0.3])
    # JAX inputs, as `Run.predict` traces it.
    mean, s = regions.mixture_moments(jnp.asarray(w), jnp.asarray(mu), jnp.asarray(sigma))
    assert isinstance(mean, jnp.ndarray)
    np.testing.assert_allclose(mean, [1.5, 0.0, 1.65], atol=1e-6)
    # Pooled horizontal second moment: 0.25 (2 x 0.01 + 2.25) + 0.75 (2 x 0.09 + 0.25), / 2.
    np.testing.assert_allclose(s, np.sqrt((0.25 * 2.27 + 0.75 * 0.43) / 2), atol=1e-6)


def test_modes_in_the_config_are_validated():
    for bad in ("0", "-2"):
        with pytest.raises(cfg.ConfigError, match=r"'model.modes' must be an int >= 1 \(mixture"):
            cfg.load_experiment("smoke", None, [f"model.modes={bad}"])
    with pytest.raises(cfg.ConfigError, match="model.modes.*expected an int"):
        cfg.load_experiment("smoke", None, ["model.modes=two"])
    config = cfg.load_experiment("synthetic_modes")
    plain = cfg.load_experiment("synthetic")
    assert config.model.modes == 3
    a, b = config.to_dict(), plain.to_dict()
    a["model"].pop("modes"), b["model"].pop("modes")
    assert a == b  # the same recipe, data and seeds otherwise
    assert "synthetic_modes" in cfg.experiment_names()
    # The step reads the mixture fields under the names the loaders give them.
    assert train_step.MODE_FIELDS == input_pipeline.MODE_FEATURES


# --- the loss ------------------------------------------------------------------------------


def test_one_mode_loss_is_the_frechet_distance_whatever_the_batch_holds():
    rng = np.random.default_rng(1)
    batch = mode_batch(rng)
    mu = rng.normal(size=(3, 4, 3)).astype(np.float32)
    sigma = rng.uniform(0.1, 1.0, (3, 4)).astype(np.float32)
    d = regions.frechet_distance(mu, sigma, batch["target_mean"], batch["target_sigma"])
    m = batch["pair_mask"].astype(np.float32)
    want = jnp.sum(d * m) / jnp.maximum(jnp.sum(m), 1.0)
    plain = {k: v for k, v in batch.items() if k not in train_step.MODE_FIELDS}
    for b in (batch, plain):
        loss, count = train_step.pair_loss((mu, sigma), b)
        assert float(loss) == float(want) and float(count) == m.sum()


def test_mixture_loss_is_mw2_to_the_target_mixture_by_hand():
    rng = np.random.default_rng(2)
    batch = mode_batch(rng)
    logits = rng.normal(size=(3, 4, 3)).astype(np.float32)
    mu = rng.normal(size=(3, 4, 3, 3)).astype(np.float32)
    sigma = rng.uniform(0.05, 0.8, (3, 4, 3)).astype(np.float32)
    w = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)

    def by_hand(with_modes: bool):
        total, n = 0.0, 0
        for i, j in zip(*np.nonzero(batch["pair_mask"]), strict=True):
            if with_modes:
                keep = batch["target_mode_mask"][i, j]
                tm = batch["target_modes"][i, j][keep]
                tw, tmu, ts = tm[:, 0] / tm[:, 0].sum(), tm[:, 1:4], tm[:, 4]
            else:
                tw, tmu, ts = [1.0], batch["target_mean"][i, j][None], [batch["target_sigma"][i, j]]
            args = (w[i, j], mu[i, j], sigma[i, j], np.asarray(tw), np.asarray(tmu), np.asarray(ts))
            total += float(regions.mixture_wasserstein(*args))
            n += 1
        return total / n, n

    plain = {k: v for k, v in batch.items() if k not in train_step.MODE_FIELDS}
    for b, with_modes in ((batch, True), (plain, False)):
        want, n = by_hand(with_modes)
        loss, count = train_step.pair_loss((logits, mu, sigma), b, 3)
        np.testing.assert_allclose(float(loss), want, rtol=1e-5)
        assert int(count) == n

    # Finite gradients, padding task slot included.
    def f(mu):
        return train_step.pair_loss((logits, mu, sigma), batch, 3)[0]

    grad = jax.grad(f)(jnp.asarray(mu))
    assert np.all(np.isfinite(grad)) and np.abs(grad).sum() > 0
    # Evaluation scores the same MW2 (numpy float64), under the d_F keys.
    eval_batch = {
        **{k: v for k, v in batch.items() if k != "pair_mask"},
        "task_index": np.zeros((3, 4), np.int32),
        "task_mask": batch["pair_mask"],
        "task_seen": np.ones((3, 4), bool),
        "heldout": np.ones(3, bool),
    }
    metrics = train_step.evaluate_batches(
        lambda p, t, b: (logits, mu, sigma), None, None, [eval_batch], pair_kinds=("seen",)
    )
    want, n = by_hand(True)
    assert metrics["eval/seen_pairs"] == n
    np.testing.assert_allclose(metrics["eval/seen_dF"], want, rtol=1e-5)


# --- training, loading, resuming -----------------------------------------------------------


def two_mode_targets(batch: dict) -> dict:
    """The batch with a two-mode mixture per pair (0.6 at the target + 0.5 m in x, 0.4 at
    - 0.5 m in y; a third, padding mode), whatever the dataset holds."""
    mean, sigma = np.asarray(batch["target_mean"]), np.asarray(batch["target_sigma"])
    modes = np.zeros(mean.shape[:2] + (3, 5), np.float32)
    modes[..., 0, :] = np.concatenate(
        [np.full_like(sigma, 0.6)[..., None], mean, sigma[..., None]], -1
    )
    modes[..., 0, 1] += 0.5
    modes[..., 1, :] = np.concatenate(
        [np.full_like(sigma, 0.4)[..., None], mean, sigma[..., None]], -1
    )
    modes[..., 1, 2] -= 0.5
    modes[..., 2, 1:4], modes[..., 2, 4] = mean, sigma
    mask = np.broadcast_to(np.arange(3) < 2, modes.shape[:3]).copy()
    return {**batch, "target_modes": modes, "target_mode_mask": mask}


def with_targets(monkeypatch, kind: str):
    """Feeds the trainer batches with two-mode targets ("modes") or none ("single")."""
    real = train_step.device_batch

    def fed(batch, **kwargs):
        if kind == "modes":
            batch = two_mode_targets(batch)
        else:
            batch = {k: v for k, v in batch.items() if k not in train_step.MODE_FIELDS}
        out = real(batch, **kwargs)
        assert ("target_modes" in out) == (kind == "modes")
        return out

    monkeypatch.setattr(train, "device_batch", fed)
    monkeypatch.setattr(train_step, "device_batch", fed)  # evaluation's


def modes_config(tfds_dir, *overrides):
    return cfg.load_experiment(
        "smoke",
        None,
        [
            f"data.dir={tfds_dir}",
            "train.batch_size=8",
            "train.log_every=1",
            "model.modes=3",
            "train.epochs=6",
            *overrides,
        ],  # fmt: skip
    )


@pytest.fixture(scope="module")
def trained(tfds_dir, tmp_path_factory):
    """A K = 3 run on two-mode targets (30 steps, saved every 5)."""
    workdir = str(tmp_path_factory.mktemp("modes_run") / "run")
    with pytest.MonkeyPatch.context() as mp:
        with_targets(mp, "modes")
        final = train.train_and_evaluate(modes_config(tfds_dir), workdir, progress=False)
    return workdir, final


def test_three_modes_train_on_target_mixtures(trained):
    workdir, final = trained
    curve = run_fixture.losses(workdir)
    assert len(curve) == final["step"] == 30 and np.all(np.isfinite(curve))
    assert np.mean(curve[-5:]) < 0.9 * np.mean(curve[:5])
    assert np.isfinite(final["eval/unseen_dF"]) and final["eval/unseen_pairs"] > 0
    print("modes curve", np.round(curve, 3).tolist(), final)


def test_three_modes_train_on_single_targets(tfds_dir, trained, tmp_path, monkeypatch):
    with_targets(monkeypatch, "single")
    final = train.train_and_evaluate(modes_config(tfds_dir), str(tmp_path), progress=False)
    curve = run_fixture.losses(tmp_path)
    assert len(curve) == 30 and np.all(np.isfinite(curve))
    assert np.mean(curve[-5:]) < 0.9 * np.mean(curve[:5])
    assert np.isfinite(final["eval/seen_dF"])
    print("single curve", np.round(curve, 3).tolist(), final)
    # The same start and first batch: the first loss differs only by the targets it is to.
    assert abs(curve[0] - run_fixture.losses(trained[0])[0]) > 1e-3


def test_a_three_mode_run_loads_and_predicts_its_modes(trained):
    run = Run.from_workdir(trained[0])
    assert run.modes == 3
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    texts = ["turn on the stove", "wash the dishes"]
    w, mu, sigma = run.predict_modes(images, texts)
    assert w.shape == (2, 2, 3) and mu.shape == (2, 2, 3, 3) and sigma.shape == (2, 2, 3)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    mean, s = run.predict(images, texts)
    assert mean.shape == (2, 2, 3) and s.shape == (2, 2)
    want_mean, want_s = regions.mixture_moments(w, mu, sigma)
    np.testing.assert_allclose(mean, want_mean, atol=1e-5)
    np.testing.assert_allclose(s, want_s, atol=1e-5)
    # Pairs agree with the grid.
    e_v = np.asarray(model.image_embeddings(run.params["clip"], run.clip_config, images))
    e_l = run.text_embeddings(texts)
    b, t = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
    pw, pmu, ps = run.pairs_modes(e_v[b.ravel()], e_l[t.ravel()])
    assert pw.shape == (4, 3) and pmu.shape == (4, 3, 3) and ps.shape == (4, 3)
    np.testing.assert_allclose(pmu.reshape(2, 2, 3, 3), mu, atol=1e-5)
    np.testing.assert_allclose(pw.reshape(2, 2, 3), w, atol=1e-5)
    pm, psig = run.pairs(e_v[b.ravel()], e_l[t.ravel()])
    np.testing.assert_allclose(pm.reshape(2, 2, 3), mean, atol=1e-5)
    np.testing.assert_allclose(psig.reshape(2, 2), s, atol=1e-5)
    empty = run.pairs_modes(e_v[:0], e_l[:0])
    assert [x.shape for x in empty] == [(0, 3), (0, 3, 3), (0, 3)]


def test_one_mode_run_predicts_one_mode():
    run = run_fixture.tiny_run()
    images = np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    mu, sigma = run.predict(images, ["open the fridge"])
    w, mu_m, sigma_m = run.predict_modes(images, ["open the fridge"])
    assert run.modes == 1 and w.shape == (2, 1, 1) and mu_m.shape == (2, 1, 1, 3)
    np.testing.assert_array_equal(w, 1.0)
    np.testing.assert_array_equal(mu_m[..., 0, :], mu)
    np.testing.assert_array_equal(sigma_m[..., 0], sigma)


def test_a_three_mode_run_resumes_exactly_and_keeps_its_modes(trained, tmp_path, monkeypatch):
    whole, _ = trained
    with_targets(monkeypatch, "modes")
    config = modes_config(checkpoints.load_config(whole).data.dir)
    # "Killed" after 7 steps: the last checkpoint is step 5, so 2 steps are redone.
    train.train_and_evaluate(config, str(tmp_path / "split"), stop_after=7, progress=False)
    for s in os.listdir(tmp_path / "split" / "checkpoints"):
        if s.isdigit() and int(s) > 5:
            shutil.rmtree(tmp_path / "split" / "checkpoints" / s)
    train.train_and_evaluate(config, str(tmp_path / "split"), progress=False)
    _, _, want = checkpoints.load_params(whole)
    _, _, got = checkpoints.load_params(str(tmp_path / "split"))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    run = Run.from_workdir(str(tmp_path / "split"))
    assert run.modes == 3 and run.predict_modes(
        np.zeros((1, 32, 32, 3), np.uint8), ["wash the dishes"]
    )[0].shape == (1, 1, 3)
    # K may not change on resume.
    other = modes_config(config.data.dir, "model.modes=2")
    with pytest.raises(train.TrainingError, match=r"model\.modes 3 -> 2"):
        train.train_and_evaluate(other, str(tmp_path / "split"), progress=False)
    # Nor between a run and its fine-tuning.
    child = cfg.load_experiment(
        "smoke", None, [f"data.dir={config.data.dir}", f"init_from={whole}"]
    )
    with pytest.raises(train.TrainingError, match="has a head of model.modes=3, this config .*=1"):
        train.train_and_evaluate(child, str(tmp_path / "child"), progress=False)
