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

With `ClipConfig.scan_layers` each `encoder` holds one `layers` subtree instead of `layers_N`:
the same leaves with a leading `[num_layers]` axis (`stack_layers` / `unstack_layers` convert;
checkpoints on disk are always per layer).

E_V is `params['vision_model']` + `params['visual_projection']`, E_L is `params['text_model']`
+ `params['text_projection']`. `encode_image` / `encode_text` take the full dict but read only
their own side, so a dict holding one side is enough.

Parity details: LayerNorm epsilon comes from the config (CLIP uses 1e-5, Flax defaults to
1e-6); the projections have no bias; the text tower is causal and pools at the end-of-text
token; QuickGELU is x * sigmoid(1.702 x) (OpenAI weights), "gelu" is the exact erf form.

Mixed precision (`ClipConfig.dtype` "bfloat16"): parameters are float32 and are cast at each
matmul, which runs in the compute dtype, as do the activations and the residual stream.
LayerNorm statistics are float32 (Flax's LayerNorm reduces in at least float32 whatever its
dtype), the attention logits are masked and soft-maxed in float32, and `encode_image` /
`encode_text` return float32.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from slapjax.clip.config import ClipConfig, TextConfig, VisionConfig

# How `ClipConfig.remat` rematerialises a layer. "dots" keeps the outputs of matmuls without
# batch dimensions, i.e. the q/k/v/out and MLP projections that hold nearly all of a layer's
# FLOPs, and recomputes the rest; the attention score and probability tensors, batched dots of
# B x heads x L x L that dominate activation memory at 577 tokens (ViT-L/14 at 336 px), are
# not kept. `checkpoint_dots` would keep those too.
REMAT_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}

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
        # Masked and soft-maxed in float32 even for bfloat16 compute.
        logits = logits.astype(jnp.float32)
        if mask is not None:
            logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
        weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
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
    """Pre-norm residual block: x + attn(ln1(x)), then x + mlp(ln2(x)).

    `scanned`: return `(x, None)`, the (carry, output) pair `nn.scan` expects.
    """

    config: VisionConfig | TextConfig
    dtype: jnp.dtype = jnp.float32
    scanned: bool = False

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
        x = x + mlp(norm(name="layer_norm2")(x))
        return (x, None) if self.scanned else x


class Encoder(nn.Module):
    """`num_hidden_layers` EncoderLayers, unrolled (`layers_N`) or scanned (`layers`)."""

    config: VisionConfig | TextConfig
    dtype: jnp.dtype = jnp.float32
    scan_layers: bool = False
    remat: str = "none"

    @nn.compact
    def __call__(self, x, mask=None):
        layer = EncoderLayer
        if self.remat != "none":
            # Inside a scan the loop already keeps XLA from merging the recomputation with the
            # forward pass, so the CSE barriers are only needed unrolled (jax.checkpoint's docs).
            layer = nn.remat(
                layer, policy=REMAT_POLICIES[self.remat], prevent_cse=not self.scan_layers
            )
        n = self.config.num_hidden_layers
        if self.scan_layers:
            # One layer's program, looped; parameters get a leading [n] axis, the mask is the
            # same for every layer.
            layers = nn.scan(
                layer,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=nn.broadcast,
                length=n,
            )
            x, _ = layers(self.config, self.dtype, scanned=True, name="layers")(x, mask)
            return x
        # Named by hand so the tree reads `layers_3`, the checkpoint's `layers.3`.
        for i in range(n):
            x = layer(self.config, self.dtype, name=f"layers_{i}")(x, mask)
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
    scan_layers: bool = False
    remat: str = "none"

    @nn.compact
    def __call__(self, pixels):
        c = self.config
        expected = (c.image_size, c.image_size, c.num_channels)
        if tuple(pixels.shape[1:]) != expected:
            raise ValueError(f"pixels must be (batch, *{expected}) NHWC, got {pixels.shape}")
        norm = functools.partial(nn.LayerNorm, epsilon=c.layer_norm_eps, dtype=self.dtype)
        x = VisionEmbeddings(c, self.dtype, name="embeddings")(pixels.astype(self.dtype))
        x = norm(name="pre_layrnorm")(x)
        x = Encoder(c, self.dtype, self.scan_layers, self.remat, name="encoder")(x)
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
    scan_layers: bool = False
    remat: str = "none"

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
        x = Encoder(c, self.dtype, self.scan_layers, self.remat, name="encoder")(x, causal)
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
    run = {"scan_layers": config.scan_layers, "remat": config.remat}
    return VisionTransformer(config.vision, dtype, **run), TextTransformer(
        config.text, dtype, **run
    )


@functools.partial(jax.jit, static_argnames="config")
def init_params(config: ClipConfig, rng: jax.Array) -> dict:
    """Fresh CLIP parameters (float32), in the layout described in the module docstring.

    Drawn in the per-layer form and stacked for `scan_layers`, so a seed gives the same
    weights in both modes.
    """
    per_layer = config.replace(scan_layers=False, remat="none")
    vision, text = _towers(per_layer)
    v_rng, t_rng, vp_rng, tp_rng = jax.random.split(rng, 4)
    size, channels = config.vision.image_size, config.vision.num_channels
    pixels = jnp.zeros((1, size, size, channels), jnp.float32)
    token_ids = jnp.zeros((1, config.text.max_position_embeddings), jnp.int32)
    v_width, t_width = config.vision.hidden_size, config.text.hidden_size
    params = {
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
    return stack_layers(params, config) if config.scan_layers else params


def param_shapes(config: ClipConfig) -> dict:
    """The params pytree of `config` as `jax.ShapeDtypeStruct`s, without allocating it."""
    return jax.eval_shape(init_params, config, jax.random.key(0))


@functools.partial(jax.jit, static_argnames="config")
def encode_image(params: dict, config: ClipConfig, pixels: jax.Array) -> jax.Array:
    """Projected image embeddings (B, projection_dim) in float32, not normalised.

    pixels: (B, H, W, 3) float32, already preprocessed (`preprocess_images`). Equals
    transformers' `CLIPModel.get_image_features`. Reads only `vision_model` and
    `visual_projection`.
    """
    vision, _ = _towers(config)
    pooled = vision.apply({"params": params["vision_model"]}, pixels)
    # A bias-free Dense, written out so the projection needs no module of its own.
    projected = pooled @ params["visual_projection"]["kernel"].astype(pooled.dtype)
    return projected.astype(jnp.float32)


@functools.partial(jax.jit, static_argnames="config")
def encode_text(params: dict, config: ClipConfig, token_ids: jax.Array) -> jax.Array:
    """Projected text embeddings (B, projection_dim) in float32, not normalised.

    token_ids: (B, L) integer ids from `tokenize` (start token, text, end-of-text token, zero
    padding). Equals transformers' `CLIPModel.get_text_features` without an attention mask.
    Reads only `text_model` and `text_projection`.
    """
    _, text = _towers(config)
    pooled = text.apply({"params": params["text_model"]}, jnp.asarray(token_ids, jnp.int32))
    projected = pooled @ params["text_projection"]["kernel"].astype(pooled.dtype)
    return projected.astype(jnp.float32)


def count_params(params: dict) -> int:
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(params)))


def param_counts(config: ClipConfig) -> dict[str, int]:
    """Parameters per tower: 'vision' (E_V: vision_model + visual_projection), 'text' (E_L:
    text_model + text_projection) and 'total' (both and logit_scale). Allocates nothing."""
    shapes = param_shapes(config)
    vision = count_params({k: shapes[k] for k in ("vision_model", "visual_projection")})
    text = count_params({k: shapes[k] for k in ("text_model", "text_projection")})
    return {"vision": vision, "text": text, "total": count_params(shapes)}


# ---------------------------------------------------------------------------------- layer stacks


def _encoders(params: dict, config: ClipConfig):
    """(tower name, its layer count, its encoder subtree) for each encoder `params` holds (a
    trainer's split of the params into trained and frozen parts may hold one or none)."""
    for tower, n in (
        ("vision_model", config.vision.num_hidden_layers),
        ("text_model", config.text.num_hidden_layers),
    ):
        if "encoder" in params.get(tower, {}):
            yield tower, n, params[tower]["encoder"]


def stack_layers(params: dict, config: ClipConfig) -> dict:
    """Per-layer params (`encoder/layers_N/...`) -> the scanned form (`encoder/layers/...`,
    each leaf with a leading [num_layers] axis), for each tower present in `params`.

    A pure tree reshape: numpy leaves stay numpy (and bit-identical), others become jax arrays.
    Everything outside the encoders is passed through, so the same call converts any
    params-shaped tree (Adam's moments, a trained/frozen split of `params`).
    """
    out = dict(params)
    for tower, n, encoder in _encoders(params, config):
        names = [f"layers_{i}" for i in range(n)]
        if sorted(encoder) != sorted(names):
            raise ValueError(
                f"{tower}/encoder: expected the per-layer params layers_0..layers_{n - 1}, "
                f"found {sorted(encoder)}"
            )
        layers = [encoder[name] for name in names]
        numpy = all(isinstance(x, np.ndarray) for x in jax.tree.leaves(layers))
        stack = np.stack if numpy else jnp.stack
        stacked = jax.tree.map(lambda *xs, stack=stack: stack(xs), *layers)
        out[tower] = {**params[tower], "encoder": {"layers": stacked}}
    return out


def unstack_layers(params: dict, config: ClipConfig) -> dict:
    """The scanned form (`encoder/layers/...`, leading [num_layers] axis) -> per-layer params
    (`encoder/layers_N/...`); the inverse of `stack_layers`, also a pure tree reshape."""
    out = dict(params)
    for tower, n, encoder in _encoders(params, config):
        if sorted(encoder) != ["layers"]:
            raise ValueError(
                f"{tower}/encoder: expected the scanned params 'layers', found {sorted(encoder)}"
            )
        stacked = encoder["layers"]
        depths = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(stacked)}
        if depths != {n}:
            raise ValueError(
                f"{tower}/encoder/layers: expected a leading axis of {n} layers, found {depths}"
            )
        layers = {f"layers_{i}": jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(n)}
        out[tower] = {**params[tower], "encoder": layers}
    return out
