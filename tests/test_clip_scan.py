"""Scanned and rematerialised CLIP towers, bf16 compute, the run options of ClipConfig.

Tiny configs with different depths per tower (3 image layers, 2 text layers), so a stack that
mixed the towers or dropped a layer could not pass.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import numpy as np
import pytest
from clip_reference import CAPTIONS, random_pixels
from tolerances import FORWARD, GRADIENT, assert_close, assert_trees_close

import slapjax.clip as clip

BASE = clip.preset("tiny")
CONFIG = BASE.replace(vision=dataclasses.replace(BASE.vision, num_hidden_layers=3))


@pytest.fixture(scope="module")
def params():
    return jax.tree.map(np.asarray, clip.init_params(CONFIG, jax.random.key(0)))


@pytest.fixture(scope="module")
def batch():
    # Eight distinct captions, so the contrastive loss has eight classes.
    captions = [*CAPTIONS, *(f"{c}, twice" for c in CAPTIONS)]
    return random_pixels(CONFIG, 8, seed=1), clip.tokenize(captions)


def _encode(params, config, batch):
    pixels, ids = batch
    return clip.encode_image(params, config, pixels), clip.encode_text(params, config, ids)


def _eqns(jaxpr):
    """Every equation of a jaxpr, including those inside scan, remat, custom_jvp, pjit, ..."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else [value]:
                if isinstance(sub, jax_core.ClosedJaxpr):
                    yield from _eqns(sub.jaxpr)
                elif isinstance(sub, jax_core.Jaxpr):
                    yield from _eqns(sub)


def _primitives(fn, *args) -> list:
    return list(_eqns(jax.make_jaxpr(fn)(*args).jaxpr))


# ---------------------------------------------------------------------------- layer stacks


def test_stack_layers_is_a_pure_reshape_and_unstack_inverts_it(params):
    stacked = clip.stack_layers(params, CONFIG)
    layers = stacked["vision_model"]["encoder"]["layers"]
    assert sorted(stacked["vision_model"]["encoder"]) == ["layers"]
    assert layers["self_attn"]["q_proj"]["kernel"].shape == (3, 32, 32)
    assert stacked["text_model"]["encoder"]["layers"]["mlp"]["fc1"]["bias"].shape == (2, 64)
    # Numpy in, numpy out, and the layer axis holds layer i at index i.
    assert isinstance(layers["mlp"]["fc2"]["kernel"], np.ndarray)
    np.testing.assert_array_equal(
        layers["mlp"]["fc2"]["kernel"][2],
        params["vision_model"]["encoder"]["layers_2"]["mlp"]["fc2"]["kernel"],
    )
    back = clip.unstack_layers(stacked, CONFIG)
    assert jax.tree.structure(back) == jax.tree.structure(params)
    jax.tree.map(np.testing.assert_array_equal, back, params)
    # One tower alone (what the trainer holds for E_V) is converted the same way.
    vision_only = {k: params[k] for k in ("vision_model", "visual_projection")}
    assert sorted(clip.stack_layers(vision_only, CONFIG)) == ["vision_model", "visual_projection"]
    # So is a part without encoder (a frozen split holding only the text tower's LayerNorm).
    part = {"text_model": {"final_layer_norm": params["text_model"]["final_layer_norm"]}}
    assert clip.stack_layers(part, CONFIG) == part == clip.unstack_layers(part, CONFIG)


def test_stack_and_unstack_refuse_the_wrong_form(params):
    stacked = clip.stack_layers(params, CONFIG)
    with pytest.raises(ValueError, match=r"vision_model/encoder: expected the per-layer params"):
        clip.stack_layers(stacked, CONFIG)
    with pytest.raises(ValueError, match=r"vision_model/encoder: expected the scanned params"):
        clip.unstack_layers(params, CONFIG)
    with pytest.raises(ValueError, match=r"leading axis of 4 layers, found \{3\}"):
        deeper = CONFIG.replace(vision=dataclasses.replace(CONFIG.vision, num_hidden_layers=4))
        clip.unstack_layers(stacked, deeper)


def test_scanned_init_is_the_stacked_unrolled_init(params):
    scanned = CONFIG.replace(scan_layers=True)
    fresh = clip.init_params(scanned, jax.random.key(0))
    jax.tree.map(np.testing.assert_array_equal, fresh, clip.stack_layers(params, CONFIG))
    assert jax.tree.map(lambda x: x.shape, clip.param_shapes(scanned)) == jax.tree.map(
        np.shape, fresh
    )
    assert clip.param_counts(scanned) == clip.param_counts(CONFIG)


# ---------------------------------------------------------------------------- same numbers


@pytest.mark.parametrize("remat", ["none", "full", "dots"])
def test_scanned_towers_give_the_unrolled_outputs(params, batch, remat):
    image, text = _encode(params, CONFIG, batch)
    scanned = CONFIG.replace(scan_layers=True, remat=remat)
    s_image, s_text = _encode(clip.stack_layers(params, CONFIG), scanned, batch)
    assert_close(s_image, image, ulps=FORWARD)
    assert_close(s_text, text, ulps=FORWARD)


def test_scan_and_remat_are_in_the_program(params, batch):
    # One scan per tower instead of a copy of every layer; remat wraps the layer either way.
    def names(config, p):
        loss = lambda p: jnp.sum(sum(jnp.sum(e) for e in _encode(p, config, batch)))
        return [e.primitive.name for e in _primitives(jax.grad(loss), p)]

    stacked = clip.stack_layers(params, CONFIG)
    assert "scan" not in names(CONFIG, params)
    assert names(CONFIG.replace(scan_layers=True), stacked).count("scan") >= 2
    assert not any("remat" in n or "checkpoint" in n for n in names(CONFIG, params))
    for scan_layers, p in ((False, params), (True, stacked)):
        config = CONFIG.replace(scan_layers=scan_layers, remat="dots")
        assert any("remat" in n or "checkpoint" in n for n in names(config, p)), scan_layers


@pytest.mark.parametrize("scan_layers", [False, True])
def test_remat_policies_give_the_same_loss_and_gradients(params, batch, scan_layers):
    pixels, ids = batch
    p = clip.stack_layers(params, CONFIG) if scan_layers else params
    results = {}
    for remat in ("none", "full", "dots"):
        config = CONFIG.replace(scan_layers=scan_layers, remat=remat)
        grad_fn = jax.jit(
            jax.value_and_grad(lambda p, c=config: clip.contrastive_loss(p, c, pixels, ids))
        )
        results[remat] = grad_fn(p)
    loss, grads = results["none"]
    assert float(loss) > 0
    # Attention key biases have zero gradient in exact arithmetic (softmax is invariant to
    # adding one number to a query's logits): theirs is rounding noise, compared at the scale
    # of the whole gradient (tests/tolerances.py).
    key_bias = lambda key: "['k_proj']['bias']" in key  # noqa: E731
    for remat in ("full", "dots"):
        assert_close(results[remat][0], loss, ulps=GRADIENT, err_msg=f"loss, remat={remat}")
        assert_trees_close(
            results[remat][1], grads, ulps=GRADIENT, zero=key_bias, err_msg=f"remat={remat}"
        )


# ---------------------------------------------------------------------------- bfloat16


@pytest.mark.parametrize("scan_layers", [False, True])
def test_bfloat16_computes_in_bf16_with_float32_params_statistics_and_outputs(
    params, batch, scan_layers
):
    config = CONFIG.replace(dtype="bfloat16", scan_layers=scan_layers)
    fresh = clip.param_shapes(config)
    assert {x.dtype for x in jax.tree.leaves(fresh)} == {jnp.dtype(jnp.float32)}
    p = clip.stack_layers(params, CONFIG) if scan_layers else params
    # The forward program: every matmul in bf16; every reduction (LayerNorm mean and variance,
    # softmax max and sum) and every exp (softmax) in float32.
    eqns = _primitives(lambda p: _encode(p, config, batch), p)
    dtypes = lambda name: {
        str(v.aval.dtype) for e in eqns if e.primitive.name == name for v in e.invars
    }
    assert dtypes("dot_general") == {"bfloat16"}
    for name in ("reduce_sum", "reduce_max", "exp", "rsqrt"):
        assert dtypes(name) == {"float32"}, name
    image, text = _encode(p, config, batch)
    assert image.dtype == text.dtype == jnp.float32
    full_image, full_text = _encode(params, CONFIG, batch)
    for half, full in ((image, full_image), (text, full_text)):
        np.testing.assert_allclose(half, full, atol=0.05 * float(jnp.abs(full).max()))


# ---------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("remat", "dot", r"ClipConfig\.remat must be one of \('none', 'full', 'dots'\), got 'dot'"),
        ("remat", None, r"ClipConfig\.remat must be one of .*, got None"),
        ("scan_layers", "yes", r"ClipConfig\.scan_layers must be True or False, got 'yes'"),
        ("scan_layers", 1, r"ClipConfig\.scan_layers must be True or False, got 1"),
        ("dtype", "bf16", r"ClipConfig\.dtype must be one of \('float32', 'bfloat16', 'float16'\)"),
    ],
)
def test_bad_run_options_name_the_field_and_the_choices(field, value, match):
    with pytest.raises(ValueError, match=match):
        CONFIG.replace(**{field: value})
    with pytest.raises(ValueError, match=match):
        clip.ClipConfig(**{field: value})


def test_run_options_are_not_part_of_the_hf_config():
    config = CONFIG.replace(dtype="bfloat16", scan_layers=True, remat="dots")
    hf = config.to_hf()
    assert not {"scan_layers", "remat"} & {*hf, *hf["vision_config"], *hf["text_config"]}
    assert hf["dtype"] == "float32"  # the stored weights' dtype, as before
    assert clip.ClipConfig.from_hf(hf) == CONFIG


def test_presets_and_parameter_counts():
    # Counts of the released models (transformers' CLIPModel of the same config).
    assert clip.param_counts(clip.preset("vit_b32")) == {
        "vision": 87_849_216,
        "text": 63_428_096,
        "total": 151_277_313,
    }
    l14, l14_336 = clip.preset("vit_l14"), clip.preset("vit_l14_336")
    assert l14_336.text == l14.text and l14_336.projection_dim == l14.projection_dim == 768
    assert l14_336.vision == dataclasses.replace(l14.vision, image_size=336)
    assert l14_336.vision.num_positions == 577
    counts = clip.param_counts(l14_336)
    # Only the position table grows: (577 - 257) positions x 1024 more than ViT-L/14.
    assert counts["vision"] - clip.param_counts(l14)["vision"] == 320 * 1024
    assert counts == {"vision": 304_293_888, "text": 123_650_304, "total": 427_944_193}
