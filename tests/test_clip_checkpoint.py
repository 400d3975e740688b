"""Loading and saving CLIP checkpoints: transformers folders, OpenAI state dicts, bad files."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch
import transformers
from clip_reference import (
    CAPTIONS,
    build_hf_model,
    hf_image_features,
    hf_text_features,
    random_pixels,
    state_dict_numpy,
)
from flax import traverse_util
from safetensors.numpy import load_file, save_file
from tolerances import FORWARD, assert_close

import slapjax.clip as clip
from slapjax.clip import CheckpointError


def assert_same_outputs(config, params, model):
    pixels = random_pixels(config, 4, seed=3)
    ids = clip.tokenize(CAPTIONS)
    assert_close(
        clip.encode_image(params, config, pixels), hf_image_features(model, pixels), ulps=FORWARD
    )
    assert_close(clip.encode_text(params, config, ids), hf_text_features(model, ids), ulps=FORWARD)


def assert_identical(a, b):
    flat_a, flat_b = traverse_util.flatten_dict(a), traverse_util.flatten_dict(b)
    assert flat_a.keys() == flat_b.keys()
    for key in flat_a:
        x, y = np.asarray(flat_a[key]), np.asarray(flat_b[key])
        assert x.dtype == y.dtype == np.float32, key
        np.testing.assert_array_equal(x, y, err_msg=str(key))


@pytest.fixture(scope="module")
def hf_folder(tmp_path_factory):
    config = clip.preset("tiny")
    model = build_hf_model(config, seed=5)
    folder = tmp_path_factory.mktemp("hf") / "tiny_clip"
    model.save_pretrained(folder)
    assert (folder / "model.safetensors").is_file()
    return config, model, folder


def test_load_hf_folder(hf_folder):
    config, model, folder = hf_folder
    loaded_config, params = clip.load(folder)
    assert loaded_config == config
    assert_same_outputs(config, params, model)


def test_scan_mode_load_then_save_hf_is_bit_identical(hf_folder, tmp_path):
    # Stacked on load, unstacked on save: the file written holds the input's tensors exactly.
    config, model, folder = hf_folder
    scanned_config, params = clip.load(folder, scan_layers=True)
    assert scanned_config == config.replace(scan_layers=True)
    assert sorted(params["vision_model"]["encoder"]) == ["layers"]
    assert_same_outputs(scanned_config, params, model)
    clip.save_hf(scanned_config, params, tmp_path / "saved")
    ours, theirs = (
        load_file(tmp_path / "saved/model.safetensors"),
        load_file(folder / "model.safetensors"),
    )
    assert ours.keys() == theirs.keys()
    for name, tensor in theirs.items():
        assert ours[name].dtype == tensor.dtype, name
        np.testing.assert_array_equal(ours[name], tensor, err_msg=name)
    # config.json says nothing of the scan; it is a run option, not the architecture.
    assert "scan_layers" not in (tmp_path / "saved/config.json").read_text()


def test_load_pytorch_model_bin_equals_safetensors(hf_folder, tmp_path):
    _, model, folder = hf_folder
    shutil.copy(folder / "config.json", tmp_path / "config.json")
    torch.save(model.state_dict(), tmp_path / "pytorch_model.bin")
    assert_identical(clip.load(tmp_path)[1], clip.load(folder)[1])


def test_load_save_hf_transformers_round_trip(hf_folder, tmp_path):
    config, model, folder = hf_folder
    _, params = clip.load(folder)
    out = clip.save_hf(config, params, tmp_path / "saved")
    reloaded, info = transformers.CLIPModel.from_pretrained(out, output_loading_info=True)
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
    reloaded.eval()
    pixels = random_pixels(config, 2, seed=4)
    np.testing.assert_array_equal(
        hf_image_features(reloaded, pixels), hf_image_features(model, pixels)
    )
    ids = clip.tokenize(CAPTIONS)
    np.testing.assert_array_equal(hf_text_features(reloaded, ids), hf_text_features(model, ids))


def test_save_hf_then_load_is_bit_identical_and_atomic(tmp_path):
    config = clip.preset("tiny")
    params = clip.params_from_hf_state_dict(config, state_dict_numpy(build_hf_model(config, 7)))
    target = tmp_path / "clip"
    target.mkdir()
    (target / "stale.txt").write_text("replaced by save_hf")
    clip.save_hf(config, params, target)
    loaded_config, loaded = clip.load(target)
    assert loaded_config == config
    assert_identical(loaded, params)
    # The old folder was replaced whole and no temporary folder is left beside it.
    assert sorted(p.name for p in target.iterdir()) == ["config.json", "model.safetensors"]
    assert [p.name for p in tmp_path.iterdir()] == ["clip"]
    # Readable like a folder made with mkdir, although it was built in a private mkdtemp one.
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o755 & ~umask
    assert (target / "model.safetensors").stat().st_mode & 0o777 == 0o644 & ~umask


# ---------------------------------------------------------------------------------- OpenAI

OPENAI_SIZE = clip.ClipConfig(
    # Heads are width / 64 in every OpenAI CLIP, which is what the loader assumes.
    vision=clip.VisionConfig(
        hidden_size=128,
        intermediate_size=256,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=32,
        patch_size=8,
    ),
    text=clip.TextConfig(
        hidden_size=128,
        intermediate_size=256,
        num_hidden_layers=3,
        num_attention_heads=2,
    ),
    projection_dim=32,
)


def to_openai_names(sd: dict[str, np.ndarray], config: clip.ClipConfig) -> dict:
    """transformers names -> OpenAI's `model.py` names, written independently of the loader."""
    out = {
        "visual.class_embedding": sd["vision_model.embeddings.class_embedding"],
        "visual.positional_embedding": sd["vision_model.embeddings.position_embedding.weight"],
        "visual.conv1.weight": sd["vision_model.embeddings.patch_embedding.weight"],
        "visual.ln_pre.weight": sd["vision_model.pre_layrnorm.weight"],
        "visual.ln_pre.bias": sd["vision_model.pre_layrnorm.bias"],
        "visual.ln_post.weight": sd["vision_model.post_layernorm.weight"],
        "visual.ln_post.bias": sd["vision_model.post_layernorm.bias"],
        "visual.proj": sd["visual_projection.weight"].T,
        "token_embedding.weight": sd["text_model.embeddings.token_embedding.weight"],
        "positional_embedding": sd["text_model.embeddings.position_embedding.weight"],
        "ln_final.weight": sd["text_model.final_layer_norm.weight"],
        "ln_final.bias": sd["text_model.final_layer_norm.bias"],
        "text_projection": sd["text_projection.weight"].T,
        "logit_scale": sd["logit_scale"],
    }
    towers = [
        ("visual.transformer", "vision_model", config.vision),
        ("transformer", "text_model", config.text),
    ]
    for ours, theirs, tower in towers:
        for i in range(tower.num_hidden_layers):
            src, dst = f"{theirs}.encoder.layers.{i}.", f"{ours}.resblocks.{i}."
            for kind in ("weight", "bias"):
                out[dst + f"attn.in_proj_{kind}"] = np.concatenate(
                    [sd[src + f"self_attn.{p}_proj.{kind}"] for p in "qkv"]
                )
                for a, b in [
                    ("attn.out_proj", "self_attn.out_proj"),
                    ("ln_1", "layer_norm1"),
                    ("ln_2", "layer_norm2"),
                    ("mlp.c_fc", "mlp.fc1"),
                    ("mlp.c_proj", "mlp.fc2"),
                ]:
                    out[dst + f"{a}.{kind}"] = sd[src + f"{b}.{kind}"]
    return out


@pytest.fixture(scope="module")
def openai_file(tmp_path_factory):
    model = build_hf_model(OPENAI_SIZE, seed=9)
    sd = to_openai_names(state_dict_numpy(model), OPENAI_SIZE)
    tensors = {k: torch.from_numpy(np.array(v, order="C")) for k, v in sd.items()}
    # OpenAI's files also hold these hyperparameters as tensors.
    tensors.update(
        input_resolution=torch.tensor(32),
        context_length=torch.tensor(77),
        vocab_size=torch.tensor(49408),
    )
    path = tmp_path_factory.mktemp("openai") / "ViT-tiny.pt"
    torch.save(tensors, path)
    return model, sd, path


def test_load_openai_state_dict(openai_file):
    model, _, path = openai_file
    config, params = clip.load(path)
    assert config == OPENAI_SIZE
    assert_same_outputs(config, params, model)


def test_openai_scan_mode_saves_the_same_file_as_unrolled(openai_file, tmp_path):
    model, _, path = openai_file
    config, params = clip.load(path, scan_layers=True)
    assert config.scan_layers and params["text_model"]["encoder"]["layers"]["mlp"]["fc1"][
        "kernel"
    ].shape == (3, 128, 256)
    assert_same_outputs(config, params, model)
    clip.save_hf(config, params, tmp_path / "scanned")
    clip.save_hf(*clip.load(path), tmp_path / "unrolled")
    for name in ("model.safetensors", "config.json"):
        assert (tmp_path / "scanned" / name).read_bytes() == (
            tmp_path / "unrolled" / name
        ).read_bytes()


def test_load_openai_torchscript_archive(openai_file, tmp_path):
    # OpenAI's release files are TorchScript archives, which torch.load(weights_only=True)
    # refuses; their weights must still load.
    _, sd, path = openai_file

    class Holder(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x

    root = Holder()
    for name, value in sd.items():
        *modules, leaf = name.split(".")
        node = root
        for part in modules:
            if not hasattr(node, part):
                node.add_module(part, Holder())
            node = getattr(node, part)
        node.register_parameter(
            leaf, torch.nn.Parameter(torch.from_numpy(value), requires_grad=False)
        )
    torch.jit.script(root).save(str(tmp_path / "ViT-tiny-jit.pt"))
    assert_identical(clip.load(tmp_path / "ViT-tiny-jit.pt")[1], clip.load(path)[1])


def test_openai_missing_tensor_is_named(openai_file, tmp_path):
    _, sd, _ = openai_file
    broken = {k: v for k, v in sd.items() if k != "transformer.resblocks.1.ln_2.bias"}
    save_file({k: np.array(v, order="C") for k, v in broken.items()}, tmp_path / "x.safetensors")
    with pytest.raises(
        CheckpointError, match=r"missing \(1\): transformer\.resblocks\.1\.ln_2\.bias"
    ):
        clip.load(tmp_path / "x.safetensors")


# ---------------------------------------------------------------------------------- bad files


def _broken_copy(folder, tmp_path, edit):
    out = tmp_path / "broken"
    shutil.copytree(folder, out)
    tensors = load_file(out / "model.safetensors")
    edit(tensors)
    save_file(tensors, out / "model.safetensors", metadata={"format": "pt"})
    return out


def test_missing_tensor_is_named(hf_folder, tmp_path):
    out = _broken_copy(hf_folder[2], tmp_path, lambda t: t.pop("text_model.final_layer_norm.bias"))
    with pytest.raises(
        CheckpointError,
        match=r"model\.safetensors.*\n.*missing \(1\): text_model\.final_layer_norm\.bias",
    ):
        clip.load(out)


def test_wrong_shape_and_unexpected_tensor_are_named_in_one_error(hf_folder, tmp_path):
    def edit(t):
        t["vision_model.embeddings.position_embedding.weight"] = np.zeros((5, 32), np.float32)
        t["vision_model.extra.weight"] = np.zeros(3, np.float32)

    out = _broken_copy(hf_folder[2], tmp_path, edit)
    with pytest.raises(CheckpointError) as info:
        clip.load(out)
    message = str(info.value)
    assert "unexpected (1): vision_model.extra.weight" in message
    assert (
        "vision_model.embeddings.position_embedding.weight: expected (17, 32), got (5, 32)"
        in message
    )


@pytest.mark.parametrize(
    "kind", ["text", "foreign_safetensors", "foreign_pickle", "bert_config", "no_weights"]
)
def test_non_clip_files_name_the_file(kind, hf_folder, tmp_path):
    if kind == "text":
        path = tmp_path / "notes.bin"
        path.write_text("not a checkpoint")
        match = "notes.bin"
    elif kind == "foreign_safetensors":
        path = tmp_path / "resnet.safetensors"
        save_file({"conv.weight": np.zeros((2, 2), np.float32)}, path)
        match = r"resnet\.safetensors: not a CLIP checkpoint"
    elif kind == "foreign_pickle":
        path = tmp_path / "list.pt"
        torch.save([torch.zeros(2)], path)
        match = "list.pt"
    elif kind == "bert_config":
        path = tmp_path / "bert"
        shutil.copytree(hf_folder[2], path)
        (path / "config.json").write_text(json.dumps({"model_type": "bert", "hidden_size": 8}))
        match = r"config\.json: not a CLIP config"
    else:
        path = tmp_path / "empty"
        path.mkdir()
        shutil.copy(hf_folder[2] / "config.json", path / "config.json")
        match = "no weights file"
    with pytest.raises(CheckpointError, match=match):
        clip.load(path)


def test_save_hf_rejects_params_of_another_config(tmp_path):
    params = clip.params_from_hf_state_dict(
        OPENAI_SIZE, state_dict_numpy(build_hf_model(OPENAI_SIZE, 1))
    )
    with pytest.raises(CheckpointError, match="wrong shape"):
        clip.save_hf(clip.preset("tiny"), params, tmp_path / "x")
    assert not list(tmp_path.iterdir())
