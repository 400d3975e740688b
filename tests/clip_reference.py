"""Reference transformers CLIP models for the CLIP tests, built offline from configs.

Random weights: transformers' own initialisation, then every tensor (LayerNorm scales and
biases included, which it sets to 1 and 0) gets Gaussian noise, so a missed transpose or a
swapped LayerNorm scale/bias cannot hide behind an identity.
"""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402

from slapjax.clip import ClipConfig  # noqa: E402


def with_activation(config: ClipConfig, act: str) -> ClipConfig:
    return config.replace(
        vision=dataclasses.replace(config.vision, hidden_act=act),
        text=dataclasses.replace(config.text, hidden_act=act),
    )


def build_hf_model(config: ClipConfig, seed: int = 0, noise: float = 0.05):
    torch.manual_seed(seed)
    model = transformers.CLIPModel(transformers.CLIPConfig(**config.to_hf())).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * noise)
    return model


def state_dict_numpy(model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _pooled(out) -> np.ndarray:
    # transformers 5 returns a BaseModelOutputWithPooling whose pooler_output is the projected
    # embedding; older versions returned the tensor itself.
    out = getattr(out, "pooler_output", out)
    return out.detach().numpy()


def hf_image_features(model, pixels_nhwc: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        pixels = torch.from_numpy(np.ascontiguousarray(pixels_nhwc.transpose(0, 3, 1, 2)))
        return _pooled(model.get_image_features(pixel_values=pixels))


def hf_text_features(model, token_ids: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return _pooled(
            model.get_text_features(input_ids=torch.from_numpy(token_ids.astype(np.int64)))
        )


def random_pixels(config: ClipConfig, batch: int, seed: int = 0) -> np.ndarray:
    size = config.vision.image_size
    return np.random.default_rng(seed).normal(size=(batch, size, size, 3)).astype(np.float32)


CAPTIONS = [
    "turn on the stove",
    "a photo of a cat",
    "Wash the dishes in the sink, then dry them.",
    "open fridge",
]
