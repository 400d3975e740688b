"""The training step: which parameters train, the optimizer, the loss, the update.

Pure functions over parameter pytrees, jitted by the loop in `slapjax.train`:

* `trainable_mask` / `effective_rules`: `config.freeze_rules` (regexes over
  "clip/vision_model/..." paths, first match wins, every parameter must match)
  decide what trains; `split_params` separates the trained from the frozen.
* `make_optimizer`: the fused AdamW of `slapjax.optim` with the head and E_V
  learning rates, warm-up and schedule from `config.optim`.
* `pair_loss` / `make_loss` / `make_update`: the Fréchet distance between each
  predicted region and its rectified target, averaged over the real pairs of a
  batch; `update(state, batch, rng) -> (state, metrics)`. With `model.modes` = K > 1
  the distance is the mixture Wasserstein distance MW2 (`regions.mixture_wasserstein`)
  between the predicted mixture and the target's (`target_mixture`), averaged the same way.
* `make_predict` / `evaluate_batches`: the held-out d_F (MW2 for K > 1) by pair kind.

The text tower never runs here: its embeddings are cached (`TextTables`,
built from `slapjax.text_cache`) and gathered by task index.
"""

from __future__ import annotations

import functools
import itertools
import re
from typing import Any

import flax
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util
from jax.experimental import multihost_utils

from slapjax import clip as clip_lib
from slapjax import model, optim, regions
from slapjax.augment import AUGMENT_STREAM
from slapjax.checkpoints import merge_params


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, bad inputs, missing files)."""


def flatten(tree) -> dict[str, Any]:
    return traverse_util.flatten_dict(tree, sep="/")


def unflatten(flat: dict[str, Any]):
    return traverse_util.unflatten_dict(flat, sep="/")


def trainable_mask(params, rules) -> dict[str, bool]:
    """{path: trains?} for every leaf; raises if a leaf matches no rule."""
    compiled = [(re.compile(pattern), action) for pattern, action in rules]
    for pattern, action in rules:
        if action not in ("train", "frozen"):
            raise TrainingError(
                f"freeze rule {pattern!r}: action must be 'train' or 'frozen', got {action!r}"
            )
    mask, uncovered = {}, []
    for path in flatten(params):
        for regex, action in compiled:
            if regex.fullmatch(path):
                mask[path] = action == "train"
                break
        else:
            uncovered.append(path)
    if uncovered:
        raise TrainingError(
            f"{len(uncovered)} parameters match no freeze rule, e.g. "
            f"{', '.join(uncovered[:5])}; add a rule to config.freeze_rules"
        )
    return mask


def effective_rules(config) -> tuple:
    """The config's rules, with E_V forced frozen when `model.train_vision` is off."""
    rules = tuple(tuple(r) for r in config.freeze_rules)
    if not config.model.train_vision:
        rules = (("clip/.*", "frozen"),) + rules
    return rules


PAIR_FIELDS = ("target_mean", "target_sigma", "task_index")
# The target mixtures, in datasets built with them: target_modes [B, T, K_max, 5] (weight,
# mean x, y, z, sigma per mode) and target_mode_mask [B, T, K_max]. Read only when K > 1.
MODE_FIELDS = ("target_modes", "target_mode_mask")
# The target headings, in datasets built with them: target_heading [B, T, 2] (ego-frame mean
# yaw, kappa) and target_mode_heading [B, T, K_max, 2] per mode; kappa 0 (the padding): none.
# Read only by a head with `model.heading`.
HEADING_FIELDS = ("target_heading", "target_mode_heading")


def pair_mask(batch: dict, eval_pairs: str | None = None, use_heldout: bool = False) -> np.ndarray:
    """bool [B, T]: which (image, task) pairs count.

    Training pairs (`eval_pairs` None): real targets of seen tasks on images
    outside the held-out block (inside it too with `use_heldout`). Evaluation:
    `eval_pairs` = "unseen" | "seen" | "all" selects by task.
    """
    mask = np.asarray(batch["task_mask"], bool)
    seen = np.asarray(batch["task_seen"], bool)
    if eval_pairs is None:
        mask = mask & seen
        if not use_heldout:
            mask &= ~np.asarray(batch["heldout"], bool)[:, None]
    elif eval_pairs == "unseen":
        mask = mask & ~seen
    elif eval_pairs == "seen":
        mask = mask & seen
    return mask


def device_batch(batch: dict, *, eval_pairs: str | None = None, use_heldout: bool = False) -> dict:
    """The arrays the step needs, with the pair mask (`pair_mask`) computed on the host."""
    mask = pair_mask(batch, eval_pairs, use_heldout)
    out = {k: np.asarray(batch[k]) for k in PAIR_FIELDS}
    out["pair_mask"] = mask
    for key in ("image", "image_emb", *MODE_FIELDS, *HEADING_FIELDS):
        if key in batch:
            out[key] = np.asarray(batch[key])
    return out


# =============================================================================
# Model and optimizer
# =============================================================================


@flax.struct.dataclass
class TextTables:
    """The cached text side, replicated on every device."""

    embeddings: jax.Array  # [S, D]
    task_strings: jax.Array  # [num_tasks, R]
    task_num: jax.Array  # [num_tasks]


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any  # trainable leaves (nested dict)
    frozen: Any  # frozen leaves (nested dict); never updated
    opt_state: Any
    text: TextTables


def init_clip(config, rng) -> tuple[clip_lib.ClipConfig, dict]:
    """CLIP config and params from `config.clip.init`, or random (`config.clip.preset`).

    The config computes as `config.model` says (`model.clip_options`: dtype, scan_layers,
    remat); with `scan_layers` the params come stacked (`[num_layers, ...]` per encoder).
    """
    options = model.clip_options(config)
    if config.clip.init:
        clip_config, params = clip_lib.load(config.clip.init, scan_layers=options["scan_layers"])
    else:
        if config.clip.preset not in clip_lib.PRESETS:
            raise TrainingError(
                f"clip.preset: unknown CLIP preset {config.clip.preset!r}; "
                f"known: {', '.join(sorted(clip_lib.PRESETS))}"
            )
        clip_config = clip_lib.preset(config.clip.preset).replace(**options)
        params = clip_lib.init_params(clip_config, rng)
    clip_config = clip_config.replace(**options)
    return clip_config, jax.tree.map(np.asarray, params)


def make_optimizer(
    config, total_steps: int, mask: dict[str, bool], params
) -> optax.GradientTransformation:
    """AdamW over the trainable parameters; CLIP learns at `vision_lr_mult` x the head's rate."""
    o = config.optim
    warmup = int(o.warmup_fraction * total_steps)

    if o.schedule == "constant":
        schedule = optax.linear_schedule(0.0, o.lr, max(warmup, 1)) if warmup else o.lr
    elif o.schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, o.lr, warmup, max(total_steps, warmup + 1)
        )
    else:
        raise TrainingError(f"optim.schedule: unknown schedule {o.schedule!r} (cosine, constant)")
    if o.name != "adamw":
        raise TrainingError(f"optim.name: unknown optimizer {o.name!r} (adamw)")
    trainable = {k: v for k, v in flatten(params).items() if mask[k]}
    # CLIP at vision_lr_mult x the head's rate (both schedules are linear in their peak).
    lr_mult = unflatten(
        {k: (o.vision_lr_mult if k.startswith("clip/") else 1.0) for k in trainable}
    )
    # Decay matrices only, not biases, LayerNorm scales or embeddings of rank < 2.
    # A scanned tower's layer leaves carry a leading [num_layers] axis that is no rank.
    decay = unflatten({k: bool(_rank(k, v) >= 2) for k, v in trainable.items()})
    # One expression per parameter (`slapjax.optim`): the same arithmetic as
    # optax.chain(clip_by_global_norm, multi_transform(adamw per label)), about 2x faster.
    return optim.fused_adamw(
        schedule,
        lr_mult=lr_mult,
        weight_decay=o.weight_decay,
        decay=decay,
        b1=o.b1,
        b2=o.b2,
        grad_clip=o.grad_clip,
    )


def _rank(path: str, value) -> int:
    """A parameter's rank per layer: stacked (`.../encoder/layers/...`) leaves less their
    layer axis (`clip.stack_layers`)."""
    return np.ndim(value) - (1 if "/encoder/layers/" in path else 0)


def split_params(params, mask):
    flat = flatten(params)
    train = unflatten({k: v for k, v in flat.items() if mask[k]}) if any(mask.values()) else {}
    frozen = (
        unflatten({k: v for k, v in flat.items() if not mask[k]}) if not all(mask.values()) else {}
    )
    return train, frozen


# =============================================================================
# Update step
# =============================================================================


def text_choice(text: TextTables, task_index, rng, rephrase: bool):
    """Which string of each pair's task is its text [B, T]: a random rephrasing, or 0."""
    if rephrase:
        n = text.task_num[task_index]
        return jax.random.randint(rng, task_index.shape, 0, jnp.iinfo(jnp.int32).max) % n
    return jnp.zeros_like(task_index)


def lookup_text(text: TextTables, task_index, rng, rephrase: bool, choice=None):
    """Text embeddings [B, T, D] per pair: a random rephrasing, or the description.

    `choice` (from `text_choice`) replaces the draw: gradient accumulation draws it for the
    whole effective batch, so micro-batches get the strings one large batch would.
    """
    if choice is None:
        choice = text_choice(text, task_index, rng, rephrase)
    string = text.task_strings[task_index, choice]
    return text.embeddings[string]


def target_mixture(batch, xp=jnp):
    """Each pair's target as a mixture: (weights [B, T, K_max], means [B, T, K_max, 3],
    sigmas [B, T, K_max]), in `xp` (jnp for the loss, np for evaluation).

    From `target_modes` (masked modes get weight 0; the real ones are renormalised to sum to
    1) when the batch has it, else the single target (`target_mean`, `target_sigma`) as one
    mode. A pair with no real mode (a padding task slot) gets its single target as its one
    mode too, so that every distance is finite before the pair mask drops it.
    """
    mean, sigma = xp.asarray(batch["target_mean"]), xp.asarray(batch["target_sigma"])
    if "target_modes" not in batch:
        return xp.ones(sigma.shape + (1,), sigma.dtype), mean[..., None, :], sigma[..., None]
    modes = xp.asarray(batch["target_modes"])
    weights = modes[..., 0]
    if "target_mode_mask" in batch:
        weights = xp.where(xp.asarray(batch["target_mode_mask"], bool), weights, 0.0)
    weights = xp.maximum(weights, 0.0)
    total = xp.sum(weights, axis=-1, keepdims=True)
    empty = ~(total > 0)  # "not >": NaN totals fall back too
    first = (xp.arange(weights.shape[-1]) == 0).astype(weights.dtype)
    weights = xp.where(empty, first, weights / xp.where(empty, 1.0, total))
    means = xp.where(empty[..., None], mean[..., None, :], modes[..., 1:4])
    sigmas = xp.where(empty, sigma[..., None], modes[..., 4])
    return weights, means, sigmas


def pair_distances(outputs, batch, modes: int = 1):
    """The distance [B, T] of each pair's predicted region (the head's `outputs`) to its
    target: d_F to (target_mean, target_sigma) for K = 1 (whatever else the batch holds),
    MW2 between the predicted and the target mixture (`target_mixture`) for K > 1."""
    if modes == 1:
        mu, sigma = outputs
        return regions.frechet_distance(mu, sigma, batch["target_mean"], batch["target_sigma"])
    weights, mu, sigma = model.mixture_outputs(outputs, modes)
    return regions.mixture_wasserstein(weights, mu, sigma, *target_mixture(batch))


@functools.cache
def _assignments(k_pred: int, k_true: int) -> np.ndarray:
    """Every map of the k_true target slots to the k_pred components, one-hot:
    [maps, k_true, k_pred] float32 (k_pred ** k_true maps; 27 for three and three)."""
    maps = itertools.product(range(k_pred), repeat=k_true)
    return np.stack([np.eye(k_pred, dtype=np.float32)[list(m)] for m in maps])


def match_modes(mu, sigma, batch, modes: int):
    """The assignment of `mode_assignment`: (v [.., K_max] the target's mode weights,
    cost [.., K, K_max] the squared Fréchet costs, chosen [.., K_max, K] one-hot: the
    component each real target mode is given)."""
    v, mu_t, sigma_t = target_mixture(batch)
    k_true = v.shape[-1]
    cost = jnp.sum((mu[..., :, None, :] - mu_t[..., None, :, :]) ** 2, axis=-1)
    cost = cost + 2.0 * (sigma[..., :, None] - sigma_t[..., None, :]) ** 2  # [.., K, K_max]
    onehot = jnp.asarray(_assignments(modes, k_true))  # [M, K_max, K]
    real = (v > 0).astype(jnp.float32)
    # Components a map gives the real modes; it must use min(K, real modes) distinct ones.
    hits = jnp.einsum("mjk,...j->...mk", onehot, real) > 0
    used = jnp.sum(hits.astype(jnp.float32), axis=-1)
    wanted = jnp.minimum(jnp.sum(real, axis=-1, keepdims=True), float(modes))
    total = jnp.einsum("mjk,...kj,...j->...m", onehot, cost, v)
    best = jnp.argmin(jnp.where(used == wanted, total, jnp.inf), axis=-1)
    return v, cost, onehot[best]


def mode_assignment(outputs, batch, modes: int):
    """The assignment term [B, T] beside MW2 for K > 1 (issue 26): every true mode is given
    its own predicted component, which is pulled to it whatever its weight, and the weights
    learn the true modes' shares by a cross-entropy whose gradient does not vanish.

    MW2 alone moves a component's mean and sigma in proportion to the transport mass it
    carries, and its logit by softmax's w (1 - w): once a component's weight is near 0 it
    gets no gradient and never comes back (docs/conventions.md, "Mixture regions"). Here the
    real target modes j (weights v_j) are mapped to components a(j) using as many distinct
    components as there are real modes (or K, if fewer), the map of least
    sum_j v_j d_F(a(j), j)^2 (the squared Fréchet cost MW2 transports under; all K^K_max
    maps are enumerated). The term is sum_j v_j d_F(a(j), j) + KL(q || w), with
    q_k = sum_{a(j) = k} v_j the weights the assignment asks for and w the predicted ones.
    It is 0 exactly where the predicted mixture is the target (where MW2 is 0 too), so it
    moves no optimum MW2 has at the target; a one-mode target asks one component for weight
    1 and the others for 0 (no spurious second mode).
    """
    logits, mu, sigma = outputs
    log_w = jax.nn.log_softmax(jnp.asarray(logits, jnp.float32), axis=-1)
    v, cost, chosen = match_modes(mu, sigma, batch, modes)
    matched = jnp.einsum("...jk,...kj->...j", chosen, cost)
    # The safe square root of `regions.frechet_distance` (0 with a zero gradient at 0).
    positive = ~(matched <= 1e-18)
    distance = jnp.where(positive, jnp.sqrt(jnp.where(positive, matched, 1.0)), 0.0)
    q = jnp.einsum("...jk,...j->...k", chosen, v)
    kl = jnp.sum(jnp.where(q > 0, q * (jnp.log(jnp.where(q > 0, q, 1.0)) - log_w), 0.0), -1)
    return jnp.sum(v * distance, axis=-1) + kl


def von_mises_log_density(direction, kappa, theta):
    """log vM(theta; mean, kappa) = kappa cos(theta - mean) - log(2 pi I0(kappa)), the mean
    given as its (cos, sin) `direction` [.., 2]; log I0(kappa) = log i0e(kappa) + kappa, which
    stays finite for any kappa >= 0 (I0 itself overflows float32 past kappa ~ 88)."""
    c = direction[..., 0] * jnp.cos(theta) + direction[..., 1] * jnp.sin(theta)
    log_i0 = jnp.log(jax.scipy.special.i0e(kappa)) + kappa
    return kappa * c - jnp.log(2.0 * jnp.pi) - log_i0


def heading_nll(heading, target):
    """(negative log-likelihood [..] of the target's mean yaw under the predicted von Mises,
    has [..] bool: whether the target has a heading, kappa > 0) for heading [.., 3]
    (cos, sin, kappa) and target [.., 2] (mean, kappa)."""
    nll = -von_mises_log_density(heading[..., :2], heading[..., 2], target[..., 0])
    return nll, target[..., 1] > 0


def heading_term(outputs, heading, batch, modes: int = 1):
    """The heading loss per pair [B, T] (0 on pairs without a heading): the von Mises NLL of
    the target heading (`heading_nll`). K > 1: every real target mode is scored under the
    heading of the component `match_modes` gives it (the components the assignment term
    pulls to it), weighted by the mode's weight over the modes with a heading.
    """
    if "target_heading" not in batch:
        raise TrainingError(
            "model.heading: the batch has no target_heading (a dataset built from scenes "
            "without headings); rebuild it with headings, or train with model.heading=false"
        )
    if modes == 1:
        nll, has = heading_nll(heading, jnp.asarray(batch["target_heading"]))
        return jnp.where(has, nll, 0.0)
    _, mu, sigma = outputs
    v, _, chosen = match_modes(mu, sigma, batch, modes)
    if "target_modes" in batch:
        target = jnp.asarray(batch["target_mode_heading"])  # [.., K_max, 2]
    else:  # the single target as the one mode (`target_mixture`)
        target = jnp.asarray(batch["target_heading"])[..., None, :]
    nll, has = heading_nll(jnp.einsum("...jk,...kc->...jc", chosen, heading), target)
    share = jnp.where(has, v, 0.0)
    total = jnp.sum(share, axis=-1)
    return jnp.sum(jnp.where(has, share * nll, 0.0), -1) / jnp.where(total > 0, total, 1.0)


def pair_objective(
    outputs,
    batch,
    modes: int = 1,
    assignment: float = 0.0,
    single: float = 1.0,
    heading=None,
    heading_weight: float = 0.0,
    term_outputs=None,
):
    """What training minimises per pair [B, T]: `pair_distances`, plus `assignment` x
    `mode_assignment` for K > 1 when `assignment` > 0 (`model.mode_assignment`), times
    `single` on the pairs whose target has one mode (`model.mode_assignment_single`: on an
    uncertain one-mode target the term spreads the components over the uncertainty, as
    winner-takes-all does, where MW2 alone keeps one point), plus `heading_weight` x
    `heading_term` when the head answered a `heading` (`model.heading_weight`).
    `term_outputs`: the same outputs by another path for the assignment term alone
    (`head_outputs`' copy whose gradient reaches only the head's output layer); None:
    `outputs`. K = 1, `assignment` = 0 and no heading are `pair_distances` itself, the
    same program."""
    d = pair_distances(outputs, batch, modes)
    if modes > 1 and assignment > 0:
        term = mode_assignment(outputs if term_outputs is None else term_outputs, batch, modes)
        if single != 1.0:
            several = jnp.sum((target_mixture(batch)[0] > 0).astype(jnp.float32), -1) > 1
            term = jnp.where(several, term, single * term)
        d = d + assignment * term
    if heading is not None and heading_weight > 0:
        d = d + heading_weight * heading_term(outputs, heading, batch, modes)
    return d


def pair_loss(
    outputs,
    batch,
    modes: int = 1,
    assignment: float = 0.0,
    single: float = 1.0,
    heading=None,
    heading_weight: float = 0.0,
    term_outputs=None,
):
    """Mean objective (`pair_objective`: the distance `pair_distances`, for K > 1 the
    `assignment` term, and the heading term) over the valid pairs, and the number of pairs."""
    d = pair_objective(
        outputs, batch, modes, assignment, single, heading, heading_weight, term_outputs
    )
    m = batch["pair_mask"].astype(jnp.float32)
    count = jnp.sum(m)
    return jnp.sum(d * m) / jnp.maximum(count, 1.0), count


def apply_head(head, head_params, e_v, e_l, heading_weight: float = 0.0):
    """(the head's outputs, its heading or None): the heading only for a head with one and a
    loss that weighs it (`heading_weight` > 0), else the call without it, as before."""
    if head.heading and heading_weight > 0:
        return head.apply({"params": head_params}, e_v, e_l, with_heading=True)
    return head.apply({"params": head_params}, e_v, e_l), None


def head_outputs(head, head_params, e_v, e_l, term_trunk: bool = True, term_image: bool = True):
    """(the head's outputs, the outputs the assignment term reads, or None: the same).

    `term_trunk` False (`model.mode_assignment_trunk`, K > 1): the term reads a second
    application of the head whose trunk and image embeddings are behind a stop-gradient,
    so its gradient reaches only the output layer ("out") and the trunk and E_V learn from
    MW2 alone, as a K = 1 model's learn from d_F. `term_image` False
    (`model.mode_assignment_image`) with the trunk's gradient on: only the image
    embeddings are behind the stop-gradient, so the whole head learns from the term and
    E_V from MW2 alone. Its values are the outputs' own.
    """
    outputs = head.apply({"params": head_params}, e_v, e_l)
    return outputs, term_outputs(head, head_params, e_v, e_l, term_trunk, term_image)


def term_outputs(head, head_params, e_v, e_l, term_trunk: bool = True, term_image: bool = True):
    """`head_outputs`' second value: None (the term reads the outputs themselves), or for
    K > 1 the head applied again with a stop-gradient on its trunk and the image embeddings
    (`term_trunk` False) or on the image embeddings alone (`term_image` False)."""
    if head.modes == 1 or (term_trunk and term_image):
        return None
    if term_trunk:
        return head.apply({"params": head_params}, jax.lax.stop_gradient(e_v), e_l)
    frozen = {k: v if k == "out" else jax.lax.stop_gradient(v) for k, v in head_params.items()}
    return head.apply({"params": frozen}, jax.lax.stop_gradient(e_v), e_l)


def make_loss(
    clip_config,
    head,
    *,
    rephrase: bool,
    cached_images: bool,
    mode_assignment: float = 0.0,
    mode_assignment_single: float = 1.0,
    heading_weight: float = 0.0,
    mode_assignment_trunk: bool = True,
    mode_assignment_image: bool = True,
):
    """(trainable params, state, batch, rng) -> (mean d_F over valid pairs, pair count).

    d_F is MW2 when `head.modes` > 1 (`pair_distances`), plus `mode_assignment` x the
    assignment term and `heading_weight` x the heading term (`pair_objective`); the
    assignment term's gradient reaches the trunk and E_V unless
    `mode_assignment_trunk` is False, E_V unless `mode_assignment_image` is False
    (`head_outputs`).
    """

    def loss_fn(train_params, state: TrainState, batch, rng):
        params = merge_params(train_params, state.frozen)
        if cached_images:
            e_v = batch["image_emb"]
        else:
            e_v = model.image_embeddings(params["clip"], clip_config, batch["image"])
        e_l = lookup_text(state.text, batch["task_index"], rng, rephrase)
        outputs, heading = apply_head(head, params["head"], e_v, e_l, heading_weight)
        term = term_outputs(
            head, params["head"], e_v, e_l, mode_assignment_trunk, mode_assignment_image
        )
        return pair_loss(
            outputs,
            batch,
            head.modes,
            mode_assignment,
            mode_assignment_single,
            heading,
            heading_weight,
            term,
        )

    return loss_fn


def make_sum_loss(
    clip_config,
    head,
    *,
    cached_images: bool,
    mode_assignment: float = 0.0,
    mode_assignment_single: float = 1.0,
    heading_weight: float = 0.0,
    mode_assignment_trunk: bool = True,
    mode_assignment_image: bool = True,
):
    """(trainable params, state, micro-batch, text choice) -> (sum of d_F over its valid
    pairs, pair count): one micro-batch's share of an accumulated step."""

    def sum_loss(train_params, state: TrainState, batch, choice):
        params = merge_params(train_params, state.frozen)
        if cached_images:
            e_v = batch["image_emb"]
        else:
            e_v = model.image_embeddings(params["clip"], clip_config, batch["image"])
        e_l = lookup_text(state.text, batch["task_index"], None, False, choice=choice)
        outputs, heading = apply_head(head, params["head"], e_v, e_l, heading_weight)
        term = term_outputs(
            head, params["head"], e_v, e_l, mode_assignment_trunk, mode_assignment_image
        )
        d = pair_objective(
            outputs,
            batch,
            head.modes,
            mode_assignment,
            mode_assignment_single,
            heading,
            heading_weight,
            term,
        )
        m = batch["pair_mask"].astype(jnp.float32)
        return jnp.sum(d * m), jnp.sum(m)

    return sum_loss


def accumulated_grads(sum_loss, state: TrainState, batch, rng, rephrase: bool):
    """(mean d_F, pairs, gradients) of an effective batch given as [N, B, ...] micro-batches.

    The gradients of each micro-batch's d_F sum are summed by a `lax.scan` and divided by the
    effective batch's pair count, which is the gradient of the mean over all its pairs: one
    batch of N x B (the text strings are drawn for all N x B images at once, as it draws them).
    """
    n, b = batch["task_index"].shape[:2]
    flat_index = batch["task_index"].reshape((n * b,) + batch["task_index"].shape[2:])
    choice = text_choice(state.text, flat_index, rng, rephrase).reshape(batch["task_index"].shape)
    value_and_grad = jax.value_and_grad(sum_loss, has_aux=True)

    def micro(carry, xs):
        grads, total, count = carry
        micro_batch, micro_choice = xs
        (s, c), g = value_and_grad(state.params, state, micro_batch, micro_choice)
        return (jax.tree.map(jnp.add, grads, g), total + s, count + c), None

    zeros = jax.tree.map(jnp.zeros_like, state.params)
    init = (zeros, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))
    (grads, total, count), _ = jax.lax.scan(micro, init, (batch, choice))
    scale = 1.0 / jnp.maximum(count, 1.0)
    return total * scale, count, jax.tree.map(lambda g: g * scale, grads)


def make_update(
    clip_config,
    head,
    optimizer,
    *,
    rephrase: bool,
    cached_images: bool,
    accum_steps: int = 1,
    augment=None,
    mode_assignment: float = 0.0,
    mode_assignment_single: float = 1.0,
    heading_weight: float = 0.0,
    mode_assignment_trunk: bool = True,
    mode_assignment_image: bool = True,
):
    """`update(state, batch, rng)`; with `accum_steps` > 1 the batch is [accum_steps, B, ...]
    micro-batches whose gradients are summed (`accumulated_grads`) before one update.

    `augment` (`slapjax.augment.Augment`, or None for none) transforms the batch first, with
    its own stream of the step's rng, so the rest of the step draws what it drew without it.
    `mode_assignment` (`model.mode_assignment`) weighs the assignment term of a mixture
    head's loss (`pair_objective`), `mode_assignment_single` its share on one-mode pairs
    (`model.mode_assignment_single`), `mode_assignment_trunk` whether its gradient reaches
    the trunk and E_V (`model.mode_assignment_trunk`), `mode_assignment_image` whether it
    reaches E_V (`model.mode_assignment_image`); they do nothing for K = 1.
    `heading_weight` (`model.heading_weight`) weighs the von Mises term of a head with a
    heading.
    """
    loss_fn = make_loss(
        clip_config,
        head,
        rephrase=rephrase,
        cached_images=cached_images,
        mode_assignment=mode_assignment,
        mode_assignment_single=mode_assignment_single,
        heading_weight=heading_weight,
        mode_assignment_trunk=mode_assignment_trunk,
        mode_assignment_image=mode_assignment_image,
    )
    sum_loss = make_sum_loss(
        clip_config,
        head,
        cached_images=cached_images,
        mode_assignment=mode_assignment,
        mode_assignment_single=mode_assignment_single,
        heading_weight=heading_weight,
        mode_assignment_trunk=mode_assignment_trunk,
        mode_assignment_image=mode_assignment_image,
    )

    def update(state: TrainState, batch, rng):
        rng = jax.random.fold_in(rng, state.step)
        if augment is not None:
            batch = augment(batch, jax.random.fold_in(rng, AUGMENT_STREAM))
        if accum_steps == 1:  # today's step, exactly
            (loss, pairs), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                state.params, state, batch, rng
            )
        else:
            loss, pairs, grads = accumulated_grads(sum_loss, state, batch, rng, rephrase)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {
            "loss": loss,
            "pairs": pairs,
            # The clipping computes the same norm: XLA reads the gradients once for both.
            "grad_norm": optax.global_norm(grads),
        }
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return update


# =============================================================================
# Evaluation
# =============================================================================


def make_predict(clip_config, head, *, cached_images: bool):
    """Jitted (params, text tables, batch) -> the head's outputs, with the description text:
    (mu, sigma), or (logits, mu, sigma) when `head.modes` > 1."""

    def predict(params, text: TextTables, batch):
        if cached_images:
            e_v = batch["image_emb"]
        else:
            e_v = model.image_embeddings(params["clip"], clip_config, batch["image"])
        e_l = lookup_text(text, batch["task_index"], None, rephrase=False)
        return head.apply({"params": params["head"]}, e_v, e_l)

    return jax.jit(predict)


def evaluate_batches(predict, params, text, batches, pair_kinds=("unseen", "seen")) -> dict:
    """Mean d_F (metres) and pair counts over `batches`, for each kind of pairs.

    A mixture head (`predict` answers (logits, mu, sigma): K > 1) is scored by MW2 to each
    pair's target mixture (`target_mixture`, numpy float64 `regions.mixture_wasserstein_np`)
    under the same keys, `eval/{kind}_dF`, so that logs and result files keep their names.

    Each process scores its own share of the examples (`make_eval_loader`); with several
    processes the sums are added over all of them, so every process returns the whole set's
    means (every process must call this, with the same number of batches).
    """
    total = dict.fromkeys(pair_kinds, 0.0)
    count = dict.fromkeys(pair_kinds, 0)
    for batch in batches:
        b = device_batch(batch, eval_pairs="all")
        outputs = predict(params, text, b)
        if len(outputs) == 2:  # one region per pair (K = 1): today's d_F
            mu, sigma = outputs
            d = regions.frechet_distance(mu, sigma, b["target_mean"], b["target_sigma"])
            d = np.asarray(d)
        else:
            logits, mu, sigma = (np.asarray(x) for x in outputs)
            weights = np.asarray(model.mixture_outputs(outputs, logits.shape[-1])[0])
            d = regions.mixture_wasserstein_np(weights, mu, sigma, *target_mixture(b, np))
        for kind in pair_kinds:
            m = pair_mask(batch, kind)
            total[kind] += float((d * m).sum())
            count[kind] += int(m.sum())
    if jax.process_count() > 1:
        sums = np.array([[total[k], count[k]] for k in pair_kinds], np.float64)
        sums = np.asarray(multihost_utils.process_allgather(sums)).sum(axis=0)
        total = {k: float(t) for k, t in zip(pair_kinds, sums[:, 0], strict=True)}
        count = {k: int(round(c)) for k, c in zip(pair_kinds, sums[:, 1], strict=True)}
    out = {}
    for kind in pair_kinds:
        out[f"eval/{kind}_dF"] = total[kind] / max(count[kind], 1)
        out[f"eval/{kind}_pairs"] = count[kind]
    return out
