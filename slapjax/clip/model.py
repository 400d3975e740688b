"""CLIP's two towers as Flax Linen modules, used through pure functions over a params dict.

Parameter layout (names mirror the transformers `CLIPModel` state dict, so the converter in
`checkpoint.py` is a rename rule plus transposes)::

    {'vision_model': {'embeddings': {'class_embedding', 'patch_embedding': {'kernel'},
                                     'position_embedding': {'embedding'}},
                      'pre_layrnorm': {...},          # sic: transformers' spelling
                      'encoder': {'layers_0': {'self_attn': {'q_proj', 'k_proj', 'v_proj',
                                                             'out_proj'},
                                               'layer_norm1', 'mlp': {'fc1', 'fc2'},
                                               'layer_norm2'}, ...},
                      'post_layernorm': {...}},
     'visual_projection': {'kernel': (vision hidden, projection_dim)},
     'text_model': {'embeddings': {'token_embedding', 'position_embedding'},
                    'encoder': {...}, 'final_layer_norm': {...}},
     'text_projection': {'kernel': (text hidden, projection_dim)},
     'logit_scale': ()}

E_V is `params['vision_model']` + `params['visual_projection']`, E_L is `params['text_model']`
+ `params['text_projection']`. `encode_image` / `encode_text` take the full dict but read only
their own side, so a dict holding one side is enough.

Parity details: LayerNorm epsilon comes from the config (CLIP uses 1e-5, Flax defaults to
1e-6); the projections have no bias; the text tower is causal and pools at the end-of-text
token; QuickGELU is x * sigmoid(1.702 x) (OpenAI weights), "gelu" is the exact erf form.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from slapjax.clip.config import ClipConfig, TextConfig, VisionConfig

# ---------------------------------------------------------------------------------- pieces


def activation(name: str):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    if name == "gelu":
        return functools.partial(jax.nn.gelu, approximate=False)
    if name in ("gelu_new", "gelu_pytorch_tanh"):
        return functools.partial(jax.nn.gelu, approximate=True)
    raise ValueError(f"unsupported activation {name!r}")


def _normal(std: float):
    return nn.initializers.normal(stddev=std)


class Attention(nn.Module):
    """Multi-head self-attention with separate q/k/v projections (transformers' layout)."""

    hidden_size: int
    num_heads: int
    num_layers: int  # only for the initialisation scale
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask=None):
        batch, length, _ = x.shape
        head_dim = self.hidden_size // self.num_heads
        # OpenAI's initialisation: residual-branch outputs shrink with depth.
        in_std = self.hidden_size**-0.5
        out_std = in_std * (2 * self.num_layers) ** -0.5
        dense = functools.partial(nn.Dense, self.hidden_size, dtype=self.dtype)
        split = lambda t: t.reshape(batch, length, self.num_heads, head_dim)
        q = split(dense(kernel_init=_normal(in_std), name="q_proj")(x))
        k = split(dense(kernel_init=_normal(in_std), name="k_proj")(x))
        v = split(dense(kernel_init=_normal(in_std), name="v_proj")(x))
        logits = jnp.einsum("bqhd,bkhd->bhqk", q * head_dim**-0.5, k)
        if mask is not None:
            logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
        # Softmax in float32 even for bfloat16 compute.
        weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(self.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(batch, length, self.hidden_size)
        return dense(kernel_init=_normal(out_std), name="out_proj")(out)


class MLP(nn.Module):
    hidden_size: int
    intermediate_size: int
    hidden_act: str
    num_layers: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        fc_std = (2 * self.hidden_size) ** -0.5
        proj_std = self.hidden_size**-0.5 * (2 * self.num_layers) ** -0.5
        x = nn.Dense(
            self.intermediate_size, dtype=self.dtype, kernel_init=_normal(fc_std), name="fc1"
        )(x)
        x = activation(self.hidden_act)(x)
        return nn.Dense(
            self.hidden_size, dtype=self.dtype, kernel_init=_normal(proj_std), name="fc2"
        )(x)


class EncoderLayer(nn.Module):
    """Pre-norm residual block: x + attn(ln1(x)), then x + mlp(ln2(x))."""

    config: VisionConfig | TextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask=None):
        c = self.config
        norm = functools.partial(nn.LayerNorm, epsilon=c.layer_norm_eps, dtype=self.dtype)
        attn = Attention(
            c.hidden_size, c.num_attention_heads, c.num_hidden_layers, self.dtype, name="self_attn"
        )
        mlp = MLP(
            c.hidden_size,
            c.intermediate_size,
            c.hidden_act,
            c.num_hidden_layers,
            self.dtype,
            name="mlp",
        )
        x = x + attn(norm(name="layer_norm1")(x), mask)
        return x + mlp(norm(name="layer_norm2")(x))


class Encoder(nn.Module):
    config: VisionConfig | TextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask=None):
        # Named by hand so the tree reads `layers_3`, the checkpoint's `layers.3`.
        for i in range(self.config.num_hidden_layers):
            x = EncoderLayer(self.config, self.dtype, name=f"layers_{i}")(x, mask)
        return x


# ---------------------------------------------------------------------------------- towers


class PatchEmbedding(nn.Module):
    """The stride-`patch` convolution of ViT as one matmul over flattened patches.

    Same parameter (`kernel`, (patch, patch, channels, width), as `nn.Conv` would hold it)
    and the same function as the convolution, but XLA's CPU backend runs the kernel gradient
    of a strided convolution several times slower than the equivalent matmul's.
    Output: (batch, patches, width), row-major over the patch grid (torch's flatten(2) of
    the NCHW convolution output).
    """

    patch: int
    width: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, pixels):
        batch, height, width_px, channels = pixels.shape
        p = self.patch
        kernel = self.param("kernel", _normal(0.02), (p, p, channels, self.width))
        gh, gw = height // p, width_px // p
        x = pixels[:, : gh * p, : gw * p]  # VALID padding drops a ragged border
        x = x.reshape(batch, gh, p, gw, p, channels).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(batch, gh * gw, p * p * channels)
        return x @ kernel.astype(self.dtype).reshape(p * p * channels, self.width)


class VisionEmbeddings(nn.Module):
    config: VisionConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, pixels):
        c = self.config
        width = c.hidden_size
        class_embedding = self.param("class_embedding", _normal(width**-0.5), (width,))
        patches = PatchEmbedding(c.patch_size, width, self.dtype, name="patch_embedding")(pixels)
        cls = jnp.broadcast_to(class_embedding.astype(patches.dtype), (patches.shape[0], 1, width))
        x = jnp.concatenate([cls, patches], axis=1)
        positions = nn.Embed(
            c.num_positions, width, embedding_init=_normal(0.01), name="position_embedding"
        )(jnp.arange(c.num_positions))
        return x + positions.astype(x.dtype)


class VisionTransformer(nn.Module):
    """pixels (B, H, W, C) float, preprocessed -> pooled class token (B, hidden_size)."""

    config: VisionConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, pixels):
        c = self.config
        expected = (c.image_size, c.image_size, c.num_channels)
        if tuple(pixels.shape[1:]) != expected:
            raise ValueError(f"pixels must be (batch, *{expected}) NHWC, got {pixels.shape}")
        norm = functools.partial(nn.LayerNorm, epsilon=c.layer_norm_eps, dtype=self.dtype)
        x = VisionEmbeddings(c, self.dtype, name="embeddings")(pixels.astype(self.dtype))
        x = norm(name="pre_layrnorm")(x)
        x = Encoder(c, self.dtype, name="encoder")(x)
        return norm(name="post_layernorm")(x[:, 0])


class TextEmbeddings(nn.Module):
    config: TextConfig

    @nn.compact
    def __call__(self, token_ids):
        c = self.config
        tokens = nn.Embed(
            c.vocab_size, c.hidden_size, embedding_init=_normal(0.02), name="token_embedding"
        )(token_ids)
        positions = nn.Embed(
            c.max_position_embeddings,
            c.hidden_size,
            embedding_init=_normal(0.01),
            name="position_embedding",
        )(jnp.arange(token_ids.shape[-1]))
        return tokens + positions


class TextTransformer(nn.Module):
    """token ids (B, L), L <= max_position_embeddings -> pooled end-of-text state (B, hidden)."""

    config: TextConfig
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, token_ids):
        c = self.config
        length = token_ids.shape[-1]
        if token_ids.ndim != 2 or length > c.max_position_embeddings:
            raise ValueError(
                f"token_ids must be (batch, <= {c.max_position_embeddings}), got {token_ids.shape}"
            )
        x = TextEmbeddings(c, name="embeddings")(token_ids).astype(self.dtype)
        # Causal only: padding sits after the end-of-text token, so it can never be attended to
        # from the pooled position, as in transformers' get_text_features without a mask.
        causal = nn.make_causal_mask(token_ids, dtype=jnp.bool_)
        x = Encoder(c, self.dtype, name="encoder")(x, causal)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name="final_layer_norm")(x)
        if c.eos_token_id == 2:
            pool_at = jnp.argmax(token_ids, axis=-1)
        else:
            # First end-of-text token (argmax of a boolean returns the first True).
            pool_at = jnp.argmax(token_ids == c.eos_token_id, axis=-1)
        return jnp.take_along_axis(x, pool_at[:, None, None], axis=1)[:, 0]


# ---------------------------------------------------------------------------------- pure API


def _towers(config: ClipConfig) -> tuple[VisionTransformer, TextTransformer]:
    dtype = jnp.dtype(config.dtype)
    return VisionTransformer(config.vision, dtype), TextTransformer(config.text, dtype)


@functools.partial(jax.jit, static_argnames="config")
def init_params(config: ClipConfig, rng: jax.Array) -> dict:
    """Fresh CLIP parameters (float32), in the layout described in the module docstring."""
    vision, text = _towers(config)
    v_rng, t_rng, vp_rng, tp_rng = jax.random.split(rng, 4)
    size, channels = config.vision.image_size, config.vision.num_channels
    pixels = jnp.zeros((1, size, size, channels), jnp.float32)
    token_ids = jnp.zeros((1, config.text.max_position_embeddings), jnp.int32)
    v_width, t_width = config.vision.hidden_size, config.text.hidden_size
    return {
        "vision_model": vision.init(v_rng, pixels)["params"],
        "visual_projection": {
            "kernel": _normal(v_width**-0.5)(vp_rng, (v_width, config.projection_dim))
        },
        "text_model": text.init(t_rng, token_ids)["params"],
        "text_projection": {
            "kernel": _normal(t_width**-0.5)(tp_rng, (t_width, config.projection_dim))
        },
        "logit_scale": jnp.asarray(config.logit_scale_init_value, jnp.float32),
    }


def param_shapes(config: ClipConfig) -> dict:
    """The params pytree of `config` as `jax.ShapeDtypeStruct`s, without allocating it."""
    return jax.eval_shape(init_params, config, jax.random.key(0))


@functools.partial(jax.jit, static_argnames="config")
def encode_image(params: dict, config: ClipConfig, pixels: jax.Array) -> jax.Array:
    """Projected image embeddings (B, projection_dim), not normalised.

    pixels: (B, H, W, 3) float32, already preprocessed (`preprocess_images`). Equals
    transformers' `CLIPModel.get_image_features`. Reads only `vision_model` and
    `visual_projection`.
    """
    vision, _ = _towers(config)
    pooled = vision.apply({"params": params["vision_model"]}, pixels)
    # A bias-free Dense, written out so the projection needs no module of its own.
    return pooled @ params["visual_projection"]["kernel"].astype(pooled.dtype)


@functools.partial(jax.jit, static_argnames="config")
def encode_text(params: dict, config: ClipConfig, token_ids: jax.Array) -> jax.Array:
    """Projected text embeddings (B, projection_dim), not normalised.

    token_ids: (B, L) integer ids from `tokenize` (start token, text, end-of-text token, zero
    padding). Equals transformers' `CLIPModel.get_text_features` without an attention mask.
    Reads only `text_model` and `text_projection`.
    """
    _, text = _towers(config)
    pooled = text.apply({"params": params["text_model"]}, jnp.asarray(token_ids, jnp.int32))
    return pooled @ params["text_projection"]["kernel"].astype(pooled.dtype)


def count_params(params: dict) -> int:
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(params)))
