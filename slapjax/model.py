"""The SLAP model: E_V and E_L (CLIP towers) and the affordance head A_theta.

    e_v = E_V(image)          CLIP image embedding (trained, or frozen)
    e_l = E_L(task text)      CLIP text embedding (always frozen, cached)
    (mu, sigma) = A_theta([e_v, e_l])

mu is the 3D mean of the task region in the image's egocentric frame (x
forward, y left, z up, metres) and sigma > 0 its ground-plane spread (metres).

With `model.modes` = K > 1 the region is a mixture of K such Gaussians: the head
answers (logits [.., K], mu [.., K, 3], sigma [.., K]) and the mixture weights are
softmax(logits); `mixture_outputs` gives (weights, mu, sigma) for every K (K = 1:
weight 1 on a length-1 mode axis). K = 1 is the paper's head, unchanged.

With `model.heading` the head also answers which way to face in each region (per mode for
K > 1): a von Mises distribution over the yaw in the image's egocentric frame, as
(cos, sin) of its mean and a concentration kappa >= 0, from the last hidden layer through a
Dense of its own ("heading"), so that "out" and the outputs above are what they are without
it. It is asked for with `with_heading=True` (`AffordanceHead.__call__`), so that the
callers which read regions alone do not change.

Both embeddings are L2-normalised before the head: CLIP is trained on cosine
similarities, so the norms carry no meaning and vary between checkpoints.

The head is a 4-layer MLP with LayerNorm. Its first layer is linear in the
concatenation [e_v, e_l], so it splits into an image part and a text part:
W [e_v; e_l] = W_v e_v + W_l e_l. The image part runs once per image and the
text part once per task string, and the pair grid [B, T] is formed by a
broadcast add. This is exactly the concatenated MLP, at a fraction of the
first layer's cost when each image is paired with every task of its take.

Parameters are one pytree: {"clip": <CLIP params, HF names>, "head": ...}.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from slapjax import clip as clip_lib

CLIP_MEAN, CLIP_STD = clip_lib.CLIP_MEAN, clip_lib.CLIP_STD
# The head's LayerNorm epsilon: flax.linen.LayerNorm's default, written out because the
# export tells the torch side (whose default, like CLIP's towers, is 1e-5).
HEAD_LAYER_NORM_EPS = 1e-6
# `normalize`: e / (|e| + EMBEDDING_EPS), for both embeddings.
EMBEDDING_EPS = 1e-6


class AffordanceHead(nn.Module):
    """A_theta: [e_v, e_l] -> (mu [.., 3], sigma [..]), or a K-mode mixture.

    `depth` Dense layers; every hidden layer is Dense -> LayerNorm -> GELU.
    `modes` = 1: the last Dense ("out") has 4 outputs (mu xyz, sigma before the softplus).
    `modes` = K > 1: it has K * 5 outputs, read as [.., K, 5] per mode (logit, mu x, y, z,
    sigma before the softplus), and the head returns (logits, mu, sigma).
    `heading`: a Dense "heading" beside "out" with 3 outputs per region (K * 3 for K > 1):
    the mean direction (x, y), normalised to (cos, sin), and kappa before the softplus.
    """

    width: int = 512
    depth: int = 4
    sigma_min: float = 0.01
    modes: int = 1
    heading: bool = False
    # The compute dtype; parameters, LayerNorm statistics and the outputs stay float32.
    dtype: str = "float32"

    @nn.compact
    def __call__(self, e_v, e_l, with_heading: bool = False):
        """e_v: [B, Dv] image embeddings; e_l: [B, T, Dl] text embeddings per pair.

        Returns mu [B, T, 3] and sigma [B, T]; with `modes` = K > 1, logits [B, T, K],
        mu [B, T, K, 3] and sigma [B, T, K] (all float32). `with_heading` (a head built with
        `heading`): (those outputs, heading), heading [B, T, 3] or [B, T, K, 3] float32 of
        (cos, sin, kappa) per region.
        """
        if self.depth < 2:
            raise ValueError(f"head depth must be >= 2, got {self.depth}")
        if not isinstance(self.modes, int) or self.modes < 1:
            raise ValueError(f"head modes must be an int >= 1, got {self.modes!r}")
        # First layer split over the concatenation (see the module docstring);
        # only one of the two parts carries the bias.
        # float32: the modules' own defaults (the dtype of the inputs), exactly as before.
        low = None if self.dtype == "float32" else jnp.dtype(self.dtype)
        dense = functools.partial(nn.Dense, dtype=low, param_dtype=jnp.float32)
        # Flax computes LayerNorm statistics in float32 whatever `dtype` is.
        norm = functools.partial(
            nn.LayerNorm, epsilon=HEAD_LAYER_NORM_EPS, dtype=low, param_dtype=jnp.float32
        )
        h_v = dense(self.width, name="in_image")(e_v)
        h_l = dense(self.width, use_bias=False, name="in_text")(e_l)
        h = h_v[:, None, :] + h_l
        h = nn.gelu(norm(name="norm_0")(h))
        for i in range(1, self.depth - 1):
            h = dense(self.width, name=f"dense_{i}")(h)
            h = nn.gelu(norm(name=f"norm_{i}")(h))
        if with_heading and not self.heading:
            raise ValueError("with_heading: this head has no heading (model.heading is off)")
        if self.modes == 1:  # the paper's head, exactly
            out = dense(4, name="out")(h).astype(jnp.float32)
            mu = out[..., :3]
            sigma = nn.softplus(out[..., 3]) + self.sigma_min
            outputs = (mu, sigma)
        else:
            out = dense(self.modes * 5, name="out")(h).astype(jnp.float32)
            out = out.reshape(out.shape[:-1] + (self.modes, 5))
            logits = out[..., 0]
            mu = out[..., 1:4]
            sigma = nn.softplus(out[..., 4]) + self.sigma_min
            outputs = (logits, mu, sigma)
        if not self.heading:
            return outputs
        # Built whenever the head has it (also when not asked for), so that init makes it.
        raw = dense(3 * self.modes, name="heading")(h).astype(jnp.float32)
        heading = heading_outputs(raw.reshape(raw.shape[:-1] + (self.modes, 3)))
        if self.modes == 1:
            heading = heading[..., 0, :]
        return (outputs, heading) if with_heading else outputs


# `heading_outputs`: the mean direction's length is at least this before it is normalised, so
# that a raw (0, 0) has a finite gradient (it never is one in practice).
HEADING_EPS = 1e-6


def heading_outputs(raw):
    """The heading Dense's raw outputs per region [.., 3] (x, y, k) -> (cos, sin, kappa):
    (x, y) / |(x, y)| and kappa = softplus(k)."""
    direction = raw[..., :2]
    norm = jnp.sqrt(jnp.sum(direction**2, axis=-1, keepdims=True) + HEADING_EPS**2)
    return jnp.concatenate([direction / norm, nn.softplus(raw[..., 2:])], axis=-1)


def heading_angles(heading):
    """(mean yaw [..] in (-pi, pi], kappa [..]) of the head's heading [.., 3] (cos, sin, kappa);
    numpy or jax arrays alike (the result is of the input's kind)."""
    xp = jnp if isinstance(heading, jax.Array) else np
    return xp.arctan2(heading[..., 1], heading[..., 0]), heading[..., 2]


def config_modes(config) -> int:
    """`config.model.modes`, K; run folders written before the field existed are K = 1."""
    return int(config.model.get("modes", 1))


def config_mode_assignment(config) -> float:
    """`config.model.mode_assignment`: the weight of the assignment term beside MW2 in a
    mixture head's loss (`train_step.mode_assignment`); run folders written before the field
    existed trained on MW2 alone (0)."""
    return float(config.model.get("mode_assignment", 0.0))


def config_mode_assignment_single(config) -> float:
    """`config.model.mode_assignment_single`: the assignment term's share on pairs whose
    target has one mode (1: the same as on the others; 0, the recipes' default: MW2 alone
    there); run folders written before the field existed had it everywhere (1)."""
    return float(config.model.get("mode_assignment_single", 1.0))


def config_heading(config) -> bool:
    """`config.model.heading`: whether the head predicts a heading per region; run folders
    written before the field existed have none."""
    return bool(config.model.get("heading", False))


def config_heading_weight(config) -> float:
    """`config.model.heading_weight`: the von Mises term's weight beside the region loss
    (read only with `model.heading`; the recipes' 0.1 when absent)."""
    return float(config.model.get("heading_weight", 0.1))


def config_mode_assignment_trunk(config) -> bool:
    """`config.model.mode_assignment_trunk`: whether the assignment term's gradient reaches
    the head's trunk and E_V (False: its output layer only); run folders written before the
    field existed had it everywhere (True)."""
    return bool(config.model.get("mode_assignment_trunk", True))


def config_mode_assignment_image(config) -> bool:
    """`config.model.mode_assignment_image`: whether the assignment term's gradient reaches
    E_V's image embeddings (False: the head alone learns from it); run folders written before
    the field existed had it (True)."""
    return bool(config.model.get("mode_assignment_image", True))


def head_from_config(config) -> AffordanceHead:
    return AffordanceHead(
        width=config.model.head_width,
        depth=config.model.head_depth,
        sigma_min=config.model.sigma_min,
        dtype=compute_dtype(config),
        modes=config_modes(config),
        heading=config_heading(config),
    )


def mixture_outputs(head_outputs, modes: int):
    """The head's outputs as a mixture for every K: (weights [.., K], mu [.., K, 3],
    sigma [.., K]).

    K = 1: `head_outputs` = (mu [.., 3], sigma [..]), one mode of weight 1. K > 1:
    (logits, mu, sigma), weights = softmax(logits) (computed in float32).
    """
    if modes == 1:
        mu, sigma = head_outputs
        mu, sigma = jnp.asarray(mu), jnp.asarray(sigma)
        return jnp.ones(sigma.shape + (1,), sigma.dtype), mu[..., None, :], sigma[..., None]
    logits, mu, sigma = head_outputs
    weights = jax.nn.softmax(jnp.asarray(logits, jnp.float32), axis=-1)
    return weights, jnp.asarray(mu), jnp.asarray(sigma)


# `model.dtype`: "auto" computes in bfloat16 on an accelerator and in float32 on a CPU (where
# bfloat16 is no faster); an explicit dtype is used as given.
DTYPES = ("auto", "float32", "bfloat16")


def compute_dtype(config) -> str:
    """The compute dtype `config.model.dtype` names on this backend ("auto" resolved)."""
    name = config.model.get("dtype", "float32")
    if name not in DTYPES:
        raise ValueError(f"model.dtype must be one of {', '.join(DTYPES)}, got {name!r}")
    if name == "auto":
        return "bfloat16" if jax.default_backend() in ("gpu", "tpu") else "float32"
    return name


def clip_options(config) -> dict:
    """ClipConfig's run options from `config.model` (dtype, scan_layers, remat).

    Run folders written before these fields existed computed unrolled, without remat.
    """
    return dict(
        dtype=compute_dtype(config),
        scan_layers=bool(config.model.get("scan_layers", False)),
        remat=config.model.get("remat", "none"),
    )


def normalize(x, eps=EMBEDDING_EPS):
    return x / (jnp.linalg.norm(x, axis=-1, keepdims=True) + eps)


def preprocess_pixels(images_uint8, image_size: int, dtype=jnp.float32):
    """uint8 [B, H, W, 3] -> CLIP-normalised float [B, S, S, 3] on device.

    Prepared frames are already square crops; a size mismatch is resized with
    bicubic filtering (as CLIP's processor does).
    """
    x = images_uint8.astype(jnp.float32) / 255.0
    if x.shape[1] != image_size or x.shape[2] != image_size:
        x = jax.image.resize(x, (x.shape[0], image_size, image_size, 3), "bicubic")
    x = (x - jnp.asarray(CLIP_MEAN)) / jnp.asarray(CLIP_STD)
    return x.astype(dtype)


def resize_notice(data_size: int | None, tower_size: int) -> str | None:
    """What the trainer says when the dataset's images are not the tower's size (None if they
    are, or if the dataset does not record its size): they are resized in every step."""
    if not data_size or int(data_size) == tower_size:
        return None
    way = "upsampled" if int(data_size) < tower_size else "downsampled"
    return (
        f"data: the dataset's {int(data_size)} px images are {way} to the tower's {tower_size} "
        f"px (bicubic) in every step; prepare with --image-size {tower_size} to train at the "
        "tower's resolution"
    )


def image_embeddings(clip_params, clip_config, images_uint8):
    """Normalised E_V(image) [B, D] from uint8 images."""
    pixels = preprocess_pixels(images_uint8, clip_config.vision.image_size)
    return normalize(clip_lib.encode_image(clip_params, clip_config, pixels).astype(jnp.float32))


def text_embeddings(clip_params, clip_config, token_ids):
    """Normalised E_L(text) [N, D] from token ids [N, 77]."""
    return normalize(clip_lib.encode_text(clip_params, clip_config, token_ids).astype(jnp.float32))


def predict(params, clip_config, head: AffordanceHead, images_uint8, e_l):
    """Regions for every (image, text) pair: mu [B, T, 3], sigma [B, T] (the head's outputs:
    (logits, mu, sigma) with a mode axis when `head.modes` > 1).

    e_l: [B, T, D] normalised text embeddings (from the cache) per image.
    """
    e_v = image_embeddings(params["clip"], clip_config, images_uint8)
    return head.apply({"params": params["head"]}, e_v, e_l)


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
