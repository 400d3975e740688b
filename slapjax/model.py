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
    """

    width: int = 512
    depth: int = 4
    sigma_min: float = 0.01
    modes: int = 1
    # The compute dtype; parameters, LayerNorm statistics and the outputs stay float32.
    dtype: str = "float32"

    @nn.compact
    def __call__(self, e_v, e_l):
        """e_v: [B, Dv] image embeddings; e_l: [B, T, Dl] text embeddings per pair.

        Returns mu [B, T, 3] and sigma [B, T]; with `modes` = K > 1, logits [B, T, K],
        mu [B, T, K, 3] and sigma [B, T, K] (all float32).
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
        if self.modes == 1:  # the paper's head, exactly
            out = dense(4, name="out")(h).astype(jnp.float32)
            mu = out[..., :3]
            sigma = nn.softplus(out[..., 3]) + self.sigma_min
            return mu, sigma
        out = dense(self.modes * 5, name="out")(h).astype(jnp.float32)
        out = out.reshape(out.shape[:-1] + (self.modes, 5))
        logits = out[..., 0]
        mu = out[..., 1:4]
        sigma = nn.softplus(out[..., 4]) + self.sigma_min
        return logits, mu, sigma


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


def config_mode_assignment_trunk(config) -> bool:
    """`config.model.mode_assignment_trunk`: whether the assignment term's gradient reaches
    the head's trunk and E_V (False: its output layer only); run folders written before the
    field existed had it everywhere (True)."""
    return bool(config.model.get("mode_assignment_trunk", True))


def head_from_config(config) -> AffordanceHead:
    return AffordanceHead(
        width=config.model.head_width,
        depth=config.model.head_depth,
        sigma_min=config.model.sigma_min,
        dtype=compute_dtype(config),
        modes=config_modes(config),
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
