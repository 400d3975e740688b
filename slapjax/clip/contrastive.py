"""Contrastive (CLIP) pretraining of both towers: the loss and a jitted train step.

Interface, for a trainer that has batches of preprocessed images and token ids::

    config = slapjax.clip.preset("tiny")
    optimizer = optax.adamw(1e-3, weight_decay=0.1)
    state = init_train_state(config, optimizer, jax.random.key(0))
    train_step = make_train_step(config, optimizer)
    for batch in batches:  # {'pixels': float32 (B, S, S, 3), 'token_ids': int32 (B, 77)}
        state, metrics = train_step(state, batch)
    slapjax.clip.save_hf(config, state.params, "runs/tiny_clip/clip")

* `contrastive_loss(params, config, pixels, token_ids, logit_scale=None) -> scalar`: the
  symmetric cross-entropy of CLIP over the batch's image-text similarity matrix. The
  temperature is `exp(params['logit_scale'])` (learned) unless `logit_scale` (a log-scale
  scalar) is given; the scale is capped at 100, as CLIP does.
* Captions may repeat in a batch (several frames of the same task). Nothing special is needed:
  equal token ids give equal text embeddings, so CLIP's one-hot targets give the same loss and
  gradients as spreading the target over all equal captions; the loss just cannot reach 0.
  The accuracy metrics count a prediction of an equal caption as correct.
* `make_train_step(config, optimizer)` returns `train_step(state, batch) -> (state, metrics)`,
  jitted, donating `state`. Metrics: loss, image->text and text->image top-1 accuracy, the
  temperature. It holds no randomness (CLIP has no dropout), so it takes no rng.
* Data parallel use: shard `batch` on the 'data' axis of a mesh and replicate `state`; the loss
  is over the whole global batch, as CLIP's is, because jit sees the global arrays.
"""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from slapjax.clip.config import ClipConfig
from slapjax.clip.model import encode_image, encode_text, init_params

MAX_LOG_SCALE = math.log(100.0)


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any


def init_train_state(
    config: ClipConfig, optimizer: optax.GradientTransformation, rng: jax.Array, params=None
) -> TrainState:
    """A fresh state (or one around given `params`, e.g. a loaded checkpoint)."""
    params = init_params(config, rng) if params is None else params
    # Jitted: run eagerly, every optimizer-state leaf would compile its own zeros kernel.
    opt_state = jax.jit(optimizer.init)(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state)


def _normalize(x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + 1e-12)


def clip_logits(params, config: ClipConfig, pixels, token_ids, logit_scale=None) -> jax.Array:
    """Image-to-text logits (B_images, B_texts): scaled cosine similarities."""
    image = _normalize(encode_image(params, config, pixels))
    text = _normalize(encode_text(params, config, token_ids))
    log_scale = params["logit_scale"] if logit_scale is None else logit_scale
    scale = jnp.exp(jnp.minimum(log_scale, MAX_LOG_SCALE))
    return scale * image @ text.T


def _positives(token_ids: jax.Array) -> jax.Array:
    """(B, B) bool: caption i equals caption j."""
    return jnp.all(token_ids[:, None, :] == token_ids[None, :, :], axis=-1)


def _loss_and_metrics(params, config, pixels, token_ids, logit_scale=None):
    logits = clip_logits(params, config, pixels, token_ids, logit_scale)
    labels = jnp.arange(logits.shape[0])
    ce = optax.softmax_cross_entropy_with_integer_labels
    loss = (ce(logits, labels).mean() + ce(logits.T, labels).mean()) / 2
    positives = _positives(jnp.asarray(token_ids))
    hit = lambda lg: jnp.take_along_axis(positives, jnp.argmax(lg, -1)[:, None], -1).mean()
    metrics = {
        "loss": loss,
        "i2t_accuracy": hit(logits),
        "t2i_accuracy": hit(logits.T),
        "temperature": jnp.exp(jnp.minimum(params["logit_scale"], MAX_LOG_SCALE)),
    }
    return loss, metrics


def contrastive_loss(params, config: ClipConfig, pixels, token_ids, logit_scale=None) -> jax.Array:
    """CLIP's symmetric InfoNCE loss over a batch of matching (image, caption) rows."""
    return _loss_and_metrics(params, config, pixels, token_ids, logit_scale)[0]


def make_train_step(config: ClipConfig, optimizer: optax.GradientTransformation):
    """`train_step(state, batch) -> (state, metrics)` for batches {'pixels', 'token_ids'}."""

    def train_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        grad_fn = jax.value_and_grad(_loss_and_metrics, has_aux=True)
        (_, metrics), grads = grad_fn(state.params, config, batch["pixels"], batch["token_ids"])
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # CLIP clips the learned log-temperature so the scale stays within [1, 100].
        params = {**params, "logit_scale": jnp.clip(params["logit_scale"], 0.0, MAX_LOG_SCALE)}
        metrics["grad_norm"] = optax.global_norm(grads)
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return jax.jit(train_step, donate_argnums=0)
