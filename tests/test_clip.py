"""Flax CLIP towers against transformers' CLIPModel, preprocessing, contrastive training."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import transformers
from clip_reference import (
    CAPTIONS,
    build_hf_model,
    hf_image_features,
    hf_text_features,
    random_pixels,
    state_dict_numpy,
    with_activation,
)
from PIL import Image
from tolerances import FORWARD, assert_close

import slapjax.clip as clip


def in_mode(config, params, scan_layers):
    """The same towers and weights, unrolled or scanned (params stacked)."""
    config = config.replace(scan_layers=scan_layers)
    return config, clip.stack_layers(params, config) if scan_layers else params


@pytest.fixture(scope="module", params=["quick_gelu", "gelu"])
def tiny(request):
    config = with_activation(clip.preset("tiny"), request.param)
    model = build_hf_model(config)
    params = clip.params_from_hf_state_dict(config, state_dict_numpy(model))
    return config, model, params


@pytest.fixture(scope="module")
def tiny_quick():
    config = clip.preset("tiny")
    model = build_hf_model(config)
    return config, model, clip.params_from_hf_state_dict(config, state_dict_numpy(model))


@pytest.mark.parametrize("scan_layers", [False, True])
def test_tiny_image_parity(tiny, scan_layers):
    config, model, params = tiny
    config, params = in_mode(config, params, scan_layers)
    pixels = random_pixels(config, 4)
    ours = np.asarray(clip.encode_image(params, config, pixels))
    assert_close(ours, hf_image_features(model, pixels), ulps=FORWARD)


@pytest.mark.parametrize("scan_layers", [False, True])
def test_tiny_text_parity(tiny, scan_layers):
    config, model, params = tiny
    config, params = in_mode(config, params, scan_layers)
    ids = clip.tokenize(CAPTIONS)
    ours = np.asarray(clip.encode_text(params, config, ids))
    assert_close(ours, hf_text_features(model, ids), ulps=FORWARD)


def test_legacy_eos_token_id_pools_at_argmax():
    # OpenAI's converted configs say eos_token_id=2; transformers then pools at argmax(ids).
    base = clip.preset("tiny")
    config = base.replace(text=dataclasses.replace(base.text, eos_token_id=2))
    model = build_hf_model(config, seed=1)
    params = clip.params_from_hf_state_dict(config, state_dict_numpy(model))
    ids = clip.tokenize(CAPTIONS)
    ours = np.asarray(clip.encode_text(params, config, ids))
    assert_close(ours, hf_text_features(model, ids), ulps=FORWARD)


@pytest.mark.slow
@pytest.mark.parametrize("scan_layers", [False, True])
def test_vit_b32_parity(scan_layers):
    config = clip.preset("vit_b32").replace(scan_layers=scan_layers)
    model = build_hf_model(config, noise=0.01)
    # The converter stacks the layers itself when the config scans.
    params = clip.params_from_hf_state_dict(config, state_dict_numpy(model))
    pixels = random_pixels(config, 2)
    ids = clip.tokenize(CAPTIONS[:2])
    image = np.asarray(clip.encode_image(params, config, pixels))
    assert_close(image, hf_image_features(model, pixels), ulps=FORWARD)
    text = np.asarray(clip.encode_text(params, config, ids))
    assert_close(text, hf_text_features(model, ids), ulps=FORWARD)


def test_vit_b32_preset_is_transformers_default_and_sizes_match():
    # transformers' default CLIPConfig is OpenAI's ViT-B/32.
    assert clip.ClipConfig.from_hf(transformers.CLIPConfig()) == clip.preset("vit_b32")
    assert clip.count_params(clip.param_shapes(clip.preset("vit_b32"))) == 151_277_313
    for name, config in clip.PRESETS.items():
        round_trip = clip.ClipConfig.from_hf(transformers.CLIPConfig(**config.to_hf()))
        assert round_trip == config, name


def test_encoders_under_user_jit_and_with_one_side_of_params(tiny_quick):
    config, _, params = tiny_quick
    pixels = random_pixels(config, 4)
    ids = clip.tokenize(CAPTIONS)
    # The trainer passes E_V's params alone, inside its own jit, with the config static.
    vision_only = {k: params[k] for k in ("vision_model", "visual_projection")}
    text_only = {k: params[k] for k in ("text_model", "text_projection")}
    image = jax.jit(clip.encode_image, static_argnames="config")(vision_only, config, pixels)
    np.testing.assert_allclose(image, clip.encode_image(params, config, pixels), atol=1e-6)
    text = jax.jit(lambda p, t: clip.encode_text(p, config, t))(text_only, ids)
    np.testing.assert_allclose(text, clip.encode_text(params, config, ids), atol=1e-6)


def test_bfloat16_compute_is_close(tiny_quick):
    config, _, params = tiny_quick
    pixels = random_pixels(config, 4)
    full = clip.encode_image(params, config, pixels)
    half = clip.encode_image(params, config.replace(dtype="bfloat16"), pixels)
    # Computed in bfloat16, returned in float32 for the head and the loss.
    assert half.dtype == jnp.float32
    np.testing.assert_allclose(half, full, atol=0.1 * float(jnp.abs(full).max()))


# ---------------------------------------------------------------------------- preprocessing


def _reference_preprocess(images, size=224):
    processor = transformers.CLIPImageProcessorPil(
        size={"shortest_edge": size}, crop_size={"height": size, "width": size}
    )
    return np.asarray(
        processor(images=images, return_tensors="np", input_data_format="channels_last")[
            "pixel_values"
        ]
    ).transpose(0, 2, 3, 1)


def test_preprocess_matches_clip_image_processor():
    rng = np.random.default_rng(0)
    arrays = [
        rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        for h, w in [(240, 320), (301, 199), (224, 224), (90, 150)]
    ]
    ours = np.concatenate([clip.preprocess_images(a) for a in arrays])
    ref = np.concatenate([_reference_preprocess([a]) for a in arrays])
    assert ours.dtype == np.float32 and ours.shape == (4, 224, 224, 3)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)
    # A uint8 NHWC batch, a list of different sizes and PIL images (grey, RGBA) all work.
    batch = rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)
    np.testing.assert_allclose(
        clip.preprocess_images(batch, 32), _reference_preprocess(list(batch), 32), atol=1e-6
    )
    np.testing.assert_array_equal(clip.preprocess_images(arrays), ours)
    pils = [Image.fromarray(arrays[0]).convert("L"), Image.fromarray(arrays[1]).convert("RGBA")]
    np.testing.assert_allclose(clip.preprocess_images(pils), _reference_preprocess(pils), atol=1e-6)
    with pytest.raises(ValueError, match="uint8"):
        clip.preprocess_images(batch.astype(np.float32))


# ---------------------------------------------------------------------------- contrastive


def _toy_batch(config, n=8):
    # Each caption names a colour; its image is that colour plus noise.
    names = ["red", "green", "blue", "yellow", "black", "white", "purple", "orange"][:n]
    colours = np.random.default_rng(1).uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    size = config.vision.image_size
    noise = np.random.default_rng(2).normal(0, 0.1, (n, size, size, 3)).astype(np.float32)
    pixels = colours[:, None, None, :] + noise
    return {"pixels": pixels, "token_ids": clip.tokenize([f"a {c} square" for c in names])}


def test_contrastive_training_lowers_loss_from_the_clip_loss():
    config = clip.preset("tiny")
    optimizer = optax.adam(3e-3)
    state = clip.init_train_state(config, optimizer, jax.random.key(0))
    step = clip.make_train_step(config, optimizer)
    batch = _toy_batch(config)

    # The loss of the first step, written out from the CLIP paper: the mean of both
    # directions' cross-entropy over the scaled cosine similarities.
    logits = clip.clip_logits(state.params, config, batch["pixels"], batch["token_ids"])
    log_p_text = jax.nn.log_softmax(logits, axis=1)
    log_p_image = jax.nn.log_softmax(logits, axis=0)
    textbook = -(jnp.trace(log_p_text) + jnp.trace(log_p_image)) / (2 * logits.shape[0])

    losses = []
    for _ in range(25):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    np.testing.assert_allclose(losses[0], textbook, rtol=1e-5)
    assert int(state.step) == 25
    assert losses[-1] < 0.5 * losses[0], losses
    assert float(metrics["i2t_accuracy"]) > 0.5
