"""Mixture regions that do not collapse (issue 26): the assignment term beside MW2.

A tiny K = 3 head trained on a fixed two-mode target among one-mode tasks (the synthetic
kitchens' proportion: most tasks are done in one place) recovers both stations and their
weights with the assignment term, and collapses on MW2 alone; on one-mode targets it gives no
spurious second mode; and K = 1 is the paper's loss and gradients, bit for bit.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from slapjax import model, regions, train_step

K = 3
SPACING = 2.0  # m between the two stations
SHARES = np.array([0.6, 0.4], np.float32)
SIGMA = 0.3
TASKS = 20
TWO_MODE = (0, 1, 2)  # 3 of 20 tasks are done in two places (the kitchens: 27 of ~150)
STEPS = 4000  # full-batch AdamW steps; the weights are the last to settle
WIDTH = 64
LR = 1e-3


def task_batch(rng, *, images=8, tasks=TASKS, two_mode=TWO_MODE):
    """Embeddings, targets and the two-mode tasks' stations [images, tasks, 2, 3]: every
    image pairs with every task; the tasks in `two_mode` have two stations 2 m apart with
    weights SHARES, placed and turned at random per image (targets are in each image's own
    frame), the others one mode at a random place per image. Target means and sigmas are
    the mixtures' moments, as the builder writes them."""
    e_v = rng.normal(size=(images, 16)).astype(np.float32)
    e_l = np.broadcast_to(rng.normal(size=(tasks, 16)).astype(np.float32), (images, tasks, 16))
    multi = np.isin(np.arange(tasks), two_mode)
    modes = np.zeros((images, tasks, K, 5), np.float32)
    modes[..., 4] = SIGMA
    single = rng.uniform([0.5, -3.0, 1.4], [4.0, 3.0, 1.6], (images, tasks, 3))
    turn = rng.uniform(0, np.pi, (images, tasks))
    half = np.stack([np.cos(turn), np.sin(turn), np.zeros_like(turn)], -1) * SPACING / 2
    stations = np.stack([single + half, single - half], axis=-2).astype(np.float32)
    modes[..., 0, 0] = np.where(multi, SHARES[0], 1.0)
    modes[..., 0, 1:4] = np.where(multi[:, None], stations[..., 0, :], single)
    modes[..., 1, 0] = np.where(multi, SHARES[1], 0.0)
    modes[..., 1, 1:4] = stations[..., 1, :]
    mask = np.zeros((images, tasks, K), bool)
    mask[..., 0] = True
    mask[..., 1] = multi
    w, mu, s = train_step.target_mixture(
        {
            "target_mean": single.astype(np.float32),
            "target_sigma": np.full((images, tasks), SIGMA, np.float32),
            "target_modes": modes,
            "target_mode_mask": mask,
        },
        np,
    )
    mean, sigma = regions.mixture_moments(w, mu, s)
    batch = {
        "target_mean": mean.astype(np.float32),
        "target_sigma": sigma.astype(np.float32),
        "target_modes": modes,
        "target_mode_mask": mask,
        "pair_mask": np.ones((images, tasks), bool),
    }
    return e_v, e_l.copy(), batch, stations


@functools.cache
def trained(assignment: float, two_mode=TWO_MODE, steps=STEPS, seed=0):
    """A tiny K = 3 head trained full-batch with AdamW on `task_batch`: its mixture
    (weights, means, sigmas) per pair, the batch and the stations."""
    rng = np.random.default_rng(seed)
    e_v, e_l, batch, stations = task_batch(rng, two_mode=two_mode)
    head = model.AffordanceHead(width=WIDTH, depth=3, modes=K)
    params = head.init(jax.random.PRNGKey(seed), e_v, e_l)["params"]
    opt = optax.adamw(LR, weight_decay=0.05)
    batch = jax.tree.map(jnp.asarray, batch)

    def loss(p):
        outputs = head.apply({"params": p}, e_v, e_l)
        return train_step.pair_loss(outputs, batch, K, assignment)[0]

    @jax.jit
    def run(p):
        def step(carry, _):
            p, s = carry
            g = jax.grad(loss)(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), None

        (p, _), _ = jax.lax.scan(step, (p, opt.init(p)), None, length=steps)
        return p

    params = run(params)
    mixture = model.mixture_outputs(head.apply({"params": params}, e_v, e_l), K)
    return tuple(np.asarray(x) for x in mixture), jax.tree.map(np.asarray, batch), stations


def recovered(weights, means, stations):
    """Per pair: do two modes sit within 0.1 m of the two stations with their shares within
    0.1? (weights [N, K], means [N, K, 3], stations [N, 2, 3].)"""
    ok = []
    for w, mu, st in zip(weights, means, stations, strict=True):
        d = np.linalg.norm(mu[:, None, :] - st[None], axis=-1)  # [K, 2]
        nearest = d.argmin(axis=0)
        ok.append(
            nearest[0] != nearest[1]
            and bool(np.all(d[nearest, [0, 1]] <= 0.1))
            and bool(np.all(np.abs(w[nearest] - SHARES) <= 0.1))
        )
    return np.asarray(ok)


def two_mode_pairs(result, tasks=TWO_MODE):
    (weights, means, _), _, stations = result
    return (
        weights[:, tasks].reshape(-1, K),
        means[:, tasks].reshape(-1, K, 3),
        stations[:, tasks].reshape(-1, 2, 3),
    )


def test_two_mode_targets_get_both_stations_with_their_weights():
    """Measured: 100%, 96% and 100% of the 24 two-mode pairs for seeds 0, 1, 2 (a pair that
    misses has both stations and a weight still settling); MW2 alone: 8%, 0%, 0%."""
    ok = recovered(*two_mode_pairs(trained(1.0)))
    assert ok.mean() >= 0.9, f"{(~ok).sum()} of {ok.size} two-mode pairs miss a station or weight"


def test_two_mode_targets_collapse_on_mw2_alone():
    """Today's training (no assignment term) on the same data: the second station is lost
    on many pairs (the failure issue 26 measured), so the test above can fail."""
    ok = recovered(*two_mode_pairs(trained(0.0)))
    assert ok.mean() < 0.5, f"MW2 alone recovered both stations on {ok.mean():.0%} of pairs"


def test_one_mode_targets_give_one_mode():
    """Every target has one mode: the K = 3 mixture is that one region (its moments within
    0.1 m in d_F) and puts no weight elsewhere (components more than 0.2 m from the target
    carry < 0.05; two components may share the one place)."""
    (weights, means, sigmas), batch, _ = trained(1.0, two_mode=(), steps=2000)
    mean, sigma = regions.mixture_moments(weights, means, sigmas)
    d = regions.frechet_distance_np(mean, sigma, batch["target_mean"], batch["target_sigma"])
    assert np.max(d) <= 0.1, f"moment-matched region {np.max(d):.3f} m from its target"
    away = np.linalg.norm(means - batch["target_mean"][..., None, :], axis=-1) > 0.2
    elsewhere = np.sum(np.where(away, weights, 0.0), axis=-1)
    assert np.max(elsewhere) < 0.05, f"a spurious mode of weight {np.max(elsewhere):.3f}"


def one_pair(modes):
    """A batch of one pair whose target modes are `modes` [(weight, x, y), ...]."""
    target = np.zeros((1, 1, K, 5), np.float32)
    target[..., 4] = SIGMA
    for k, (w, x, y) in enumerate(modes):
        target[0, 0, k] = [w, x, y, 1.5, SIGMA]
    mask = np.zeros((1, 1, K), bool)
    mask[0, 0, : len(modes)] = True
    return {
        "target_mean": np.zeros((1, 1, 3), np.float32),
        "target_sigma": np.full((1, 1), SIGMA, np.float32),
        "target_modes": target,
        "target_mode_mask": mask,
        "pair_mask": np.ones((1, 1), bool),
    }


def prediction(logits, xy):
    mu = np.zeros((1, 1, K, 3), np.float32)
    mu[0, 0, :, :2] = xy
    mu[..., 2] = 1.5
    return (
        jnp.asarray(np.asarray(logits, np.float32)[None, None]),
        jnp.asarray(mu),
        jnp.full((1, 1, K), SIGMA, jnp.float32),
    )


def test_assignment_term_by_hand_and_the_gradient_a_dead_component_gets():
    """The term is 0 at the target (any order of the components); on the collapse issue 26
    measured (one mode of weight ~1 between the two stations, the others far and ~0) it is
    the stations' distances to their components plus the weights' KL, and it moves the dead
    component towards its station by about its station's share, where MW2 moves it by
    about its weight (e^-10)."""
    two = one_pair([(0.6, 2.0, 1.0), (0.4, 2.0, -1.0)])
    exact = prediction([np.log(0.4), -1e4, np.log(0.6)], [[2.0, -1.0], [9.0, 9.0], [2.0, 1.0]])
    assert abs(float(train_step.mode_assignment(exact, two, K)[0, 0])) < 1e-5
    one = one_pair([(1.0, 3.0, 0.5)])
    single = prediction([-1e4, 0.0, -1e4], [[0.0, 0.0], [3.0, 0.5], [5.0, 5.0]])
    assert abs(float(train_step.mode_assignment(single, one, K)[0, 0])) < 1e-5

    far = np.array([6.0, -4.0])
    collapsed = prediction([0.0, -10.0, -10.0], [[2.0, 0.2], far, [-6.0, 6.0]])
    log_w = np.asarray(jax.nn.log_softmax(collapsed[0][0, 0]), np.float64)
    # Station 1 (0.6) to the middle component (0.8 m), station 2 (0.4) to the nearer free one.
    kl = 0.6 * (np.log(0.6) - log_w[0]) + 0.4 * (np.log(0.4) - log_w[1])
    want = 0.6 * 0.8 + 0.4 * np.linalg.norm(far - [2.0, -1.0]) + kl
    got = float(train_step.mode_assignment(collapsed, two, K)[0, 0])
    np.testing.assert_allclose(got, want, rtol=1e-5)

    def dead_mean_gradient(assignment):
        def loss(mu):
            outputs = (collapsed[0], mu, collapsed[2])
            return train_step.pair_loss(outputs, two, K, assignment)[0]

        return np.linalg.norm(np.asarray(jax.grad(loss)(collapsed[1]))[0, 0, 1])

    assert dead_mean_gradient(0.0) < 1e-3  # MW2 alone: the dead component stays where it is
    np.testing.assert_allclose(dead_mean_gradient(1.0), 0.4, rtol=0.05)


def reference_pair_loss(outputs, batch):
    """The K = 1 loss as it was before issue 26 (mean d_F over the valid pairs)."""
    mu, sigma = outputs
    d = regions.frechet_distance(mu, sigma, batch["target_mean"], batch["target_sigma"])
    m = batch["pair_mask"].astype(jnp.float32)
    return jnp.sum(d * m) / jnp.maximum(jnp.sum(m), 1.0)


def test_one_mode_loss_and_gradients_are_the_papers_bit_for_bit():
    """K = 1 with the assignment weight on (as every recipe's config now has it) is the
    paper's loss: the same value and the same gradients, bit for bit, as before the change."""
    rng = np.random.default_rng(4)
    e_v, e_l, batch, _ = task_batch(rng, images=4, tasks=5, two_mode=(1,))
    batch["pair_mask"][0, 2] = False
    head = model.AffordanceHead(width=32, depth=3, modes=1)
    params = head.init(jax.random.PRNGKey(1), e_v, e_l)["params"]

    def new(p, assignment, single=1.0, trunk=True):
        outputs, term = train_step.head_outputs(head, p, e_v, e_l, trunk)
        return train_step.pair_loss(outputs, batch, 1, assignment, single, term_outputs=term)[0]

    def old(p):
        return reference_pair_loss(head.apply({"params": p}, e_v, e_l), batch)

    want, want_grad = jax.jit(jax.value_and_grad(old))(params)
    for assignment, single, trunk in ((0.0, 1.0, True), (1.0, 1.0, True), (1.0, 0.0, False)):
        got, got_grad = jax.jit(jax.value_and_grad(new), static_argnums=(1, 2, 3))(
            params, assignment, single, trunk
        )
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        jax.tree.map(
            lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
            got_grad,
            want_grad,
        )


def test_the_terms_share_on_one_mode_pairs():
    """`single` (model.mode_assignment_single) scales the term on one-mode pairs only: 0
    leaves them MW2 alone and the two-mode pairs as they were."""
    rng = np.random.default_rng(5)
    _, _, batch, _ = task_batch(rng, images=3, tasks=4, two_mode=(1, 3))
    logits = jnp.asarray(rng.normal(size=(3, 4, K)), jnp.float32)
    mu = jnp.asarray(rng.normal(size=(3, 4, K, 3)), jnp.float32)
    outputs = (logits, mu, jnp.full((3, 4, K), SIGMA, jnp.float32))
    mw2 = np.asarray(train_step.pair_distances(outputs, batch, K))
    term = np.asarray(train_step.mode_assignment(outputs, batch, K))
    for single in (0.0, 0.5, 1.0):
        got = np.asarray(train_step.pair_objective(outputs, batch, K, 2.0, single))
        np.testing.assert_array_equal(got[:, [1, 3]], (mw2 + 2.0 * term)[:, [1, 3]])
        want = mw2 + 2.0 * single * term
        np.testing.assert_allclose(got[:, [0, 2]], want[:, [0, 2]], rtol=1e-6)


def term_gradients(seed: int, key: int, trunk: bool, image: bool):
    """(params, full, cut, mw2) on a batch with two-mode targets: each of the three a
    (loss, (head-parameter gradients, image-embedding gradients)) — with the assignment term,
    with it behind the stop-gradient `head_outputs(..., trunk, image)` puts it, and MW2 alone."""
    rng = np.random.default_rng(seed)
    e_v, e_l, batch, _ = task_batch(rng, images=4, tasks=6, two_mode=(1, 4))
    head = model.AffordanceHead(width=32, depth=3, modes=K)
    params = head.init(jax.random.PRNGKey(key), e_v, e_l)["params"]

    def loss(p, v, assignment, trunk, image):
        outputs, term = train_step.head_outputs(head, p, v, e_l, trunk, image)
        return train_step.pair_loss(outputs, batch, K, assignment, 0.0, term_outputs=term)[0]

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), static_argnums=(2, 3, 4))
    full = grad(params, e_v, 1.0, True, True)
    cut = grad(params, e_v, 1.0, trunk, image)
    mw2 = grad(params, e_v, 0.0, True, True)
    return params, full, cut, mw2


def test_the_term_behind_a_stop_gradient_reaches_only_the_output_layer():
    """`model.mode_assignment_trunk` False: the loss is the same, the output layer gets the
    term's gradient as before, and the trunk and the image embeddings get MW2's alone."""
    params, *runs = term_gradients(6, 2, trunk=False, image=True)
    (full, (full_p, full_v)), (cut, (cut_p, cut_v)), (mw2, (mw2_p, mw2_v)) = runs
    np.testing.assert_allclose(float(cut), float(full), rtol=1e-6)
    assert float(full) > float(mw2) + 0.1  # the term is there, and large enough to matter
    close = functools.partial(np.testing.assert_allclose, rtol=1e-4, atol=1e-6)
    jax.tree.map(close, cut_p["out"], full_p["out"])
    trunk = [k for k in params if k != "out"]
    for k in trunk:
        jax.tree.map(close, cut_p[k], mw2_p[k])
    close(cut_v, mw2_v)
    # ... where the term's own gradient into the trunk is not small (the test can fail).
    assert np.linalg.norm(np.asarray(full_v - mw2_v)) > 0.1 * np.linalg.norm(np.asarray(mw2_v))


def test_the_term_behind_a_stop_gradient_on_the_image_reaches_the_whole_head_only():
    """`model.mode_assignment_image` False (the trunk's gradient on): the loss is the same,
    every head parameter gets the term's gradient as before, and the image embeddings get
    MW2's alone."""
    params, *runs = term_gradients(7, 3, trunk=True, image=False)
    (full, (full_p, full_v)), (cut, (cut_p, cut_v)), (_, (_, mw2_v)) = runs
    np.testing.assert_allclose(float(cut), float(full), rtol=1e-6)
    close = functools.partial(np.testing.assert_allclose, rtol=1e-4, atol=1e-6)
    jax.tree.map(close, cut_p, full_p)
    close(cut_v, mw2_v)
    assert np.linalg.norm(np.asarray(full_v - mw2_v)) > 0.1 * np.linalg.norm(np.asarray(mw2_v))
    # Both switches on is the one application of the head, as before (no second output,
    # decided from the switches before any input is read).
    head = model.AffordanceHead(width=32, depth=3, modes=K)
    assert train_step.term_outputs(head, params, None, None, True, True) is None
