"""CLIP architecture configuration, read from and written as a transformers `CLIPConfig` dict.

`ClipConfig` is a frozen (hashable) dataclass so it can be a static argument of `jax.jit`.
Field names are the transformers ones, so `ClipConfig.from_hf(json.load(open("config.json")))`
and `config.to_hf()` are plain field copies. Fields transformers has but the forward pass
does not use (dropout, initializer ranges, id2label, ...) are dropped on read and written back
with transformers' defaults.

Three fields say how the towers run, not what they are, and are not part of the transformers
config (`from_hf` leaves them at their defaults, `to_hf` does not write them):

* `dtype`: the compute dtype ("float32" | "bfloat16" | "float16"); parameters stay float32.
* `scan_layers`: run each encoder's layers with `nn.scan` over parameters stacked on a leading
  layer axis (`encoder/layers/...`, `[num_layers, ...]`) instead of one module per layer
  (`encoder/layers_0/...`), so the compiled program holds one layer, not `num_layers`.
* `remat`: rematerialise each layer in the backward pass: "none", "full" (save nothing), or
  "dots" (save only the weight matmuls' outputs; see `model.REMAT_POLICIES`).

Presets: `preset("vit_b32" | "vit_b16" | "vit_l14" | "vit_l14_336" | "tiny")`. The first four
are OpenAI's released architectures (QuickGELU, LayerNorm epsilon 1e-5); `tiny` is a test and
synthetic-pretraining size that keeps the real 49408-token vocabulary and 77-token context so
the real tokenizer feeds it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

ACTIVATIONS = ("quick_gelu", "gelu", "gelu_new", "gelu_pytorch_tanh")
DTYPES = ("float32", "bfloat16", "float16")
REMAT = ("none", "full", "dots")


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    image_size: int = 224
    patch_size: int = 32
    num_channels: int = 3
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_positions(self) -> int:
        # One extra position for the class token.
        return self.num_patches + 1


@dataclasses.dataclass(frozen=True)
class TextConfig:
    vocab_size: int = 49408
    hidden_size: int = 512
    intermediate_size: int = 2048
    num_hidden_layers: int = 12
    num_attention_heads: int = 8
    max_position_embeddings: int = 77
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    pad_token_id: int = 1
    bos_token_id: int = 49406
    # transformers pools at the first `eos_token_id`, except for the legacy value 2 found in
    # OpenAI's converted configs, where it pools at the argmax token id (also the end of text,
    # which is the largest id in the vocabulary).
    eos_token_id: int = 49407


@dataclasses.dataclass(frozen=True)
class ClipConfig:
    vision: VisionConfig = VisionConfig()
    text: TextConfig = TextConfig()
    projection_dim: int = 512
    logit_scale_init_value: float = 2.6592
    # How the towers run (module docstring); none of these is part of the checkpoint.
    dtype: str = "float32"
    scan_layers: bool = False
    remat: str = "none"

    def __post_init__(self):
        # The run options come from experiment configs, so a typo fails here, naming the field.
        if self.dtype not in DTYPES:
            raise ValueError(f"ClipConfig.dtype must be one of {DTYPES}, got {self.dtype!r}")
        if not isinstance(self.scan_layers, bool):
            raise ValueError(
                f"ClipConfig.scan_layers must be True or False, got {self.scan_layers!r}"
            )
        if self.remat not in REMAT:
            raise ValueError(f"ClipConfig.remat must be one of {REMAT}, got {self.remat!r}")

    def replace(self, **changes: Any) -> ClipConfig:
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ transformers dicts

    @classmethod
    def from_hf(cls, hf: Any) -> ClipConfig:
        """Builds a config from a transformers `CLIPConfig` (object or its `to_dict()`/JSON)."""
        if hasattr(hf, "to_dict"):
            hf = hf.to_dict()
        if not isinstance(hf, dict):
            raise TypeError(f"expected a CLIPConfig dict, got {type(hf).__name__}")
        model_type = hf.get("model_type", "clip")
        # Configs written by old transformers versions also carry `*_config_dict`, which
        # transformers lets override `*_config`.
        subs = {
            key: {**(hf.get(key) or {}), **(hf.get(f"{key}_dict") or {})}
            for key in ("vision_config", "text_config")
        }
        if model_type != "clip" or not all(key in hf or f"{key}_dict" in hf for key in subs):
            raise ValueError(
                f"not a CLIP config (model_type={model_type!r}, needs 'vision_config' and "
                "'text_config')"
            )
        vision = _pick(VisionConfig, subs["vision_config"])
        text = _pick(TextConfig, subs["text_config"])
        config = cls(
            vision=vision,
            text=text,
            projection_dim=int(hf.get("projection_dim", 512)),
            logit_scale_init_value=float(hf.get("logit_scale_init_value", 2.6592)),
        )
        config.validate()
        return config

    def to_hf(self) -> dict[str, Any]:
        """The `config.json` dict that `transformers.CLIPConfig` / `CLIPModel` read."""
        vision = dataclasses.asdict(self.vision)
        vision.update(model_type="clip_vision_model", projection_dim=self.projection_dim)
        text = dataclasses.asdict(self.text)
        text.update(model_type="clip_text_model", projection_dim=self.projection_dim)
        return {
            "architectures": ["CLIPModel"],
            "model_type": "clip",
            "projection_dim": self.projection_dim,
            "logit_scale_init_value": self.logit_scale_init_value,
            "initializer_factor": 1.0,
            "dtype": "float32",
            "text_config": text,
            "vision_config": vision,
        }

    def validate(self) -> None:
        for name, tower in (("vision", self.vision), ("text", self.text)):
            if tower.hidden_size % tower.num_attention_heads:
                raise ValueError(
                    f"{name}: hidden_size {tower.hidden_size} is not divisible by "
                    f"num_attention_heads {tower.num_attention_heads}"
                )
            if tower.hidden_act not in ACTIVATIONS:
                raise ValueError(f"{name}: unsupported hidden_act {tower.hidden_act!r}")
        if self.vision.image_size % self.vision.patch_size:
            raise ValueError(
                f"vision: image_size {self.vision.image_size} is not a multiple of "
                f"patch_size {self.vision.patch_size}"
            )


def _pick(cls: type, hf: dict[str, Any]):
    """Copies the fields `cls` knows from a transformers sub-config dict, checking types."""
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in hf or hf[field.name] is None:
            continue
        value = hf[field.name]
        if field.name in ("image_size", "patch_size") and isinstance(value, (list, tuple)):
            # transformers allows (h, w); only square images and patches are CLIP's.
            if len(set(value)) != 1:
                raise ValueError(f"non-square {field.name} {value} is not supported")
            value = value[0]
        if field.name == "eos_token_id" and isinstance(value, (list, tuple)):
            value = value[0]
        kwargs[field.name] = type(field.default)(value)
    return cls(**kwargs)


_B_TEXT = TextConfig(hidden_size=512, intermediate_size=2048, num_attention_heads=8)

PRESETS: dict[str, ClipConfig] = {
    "vit_b32": ClipConfig(
        vision=VisionConfig(patch_size=32),
        text=_B_TEXT,
        projection_dim=512,
    ),
    "vit_b16": ClipConfig(
        vision=VisionConfig(patch_size=16),
        text=_B_TEXT,
        projection_dim=512,
    ),
    "vit_l14": ClipConfig(
        vision=VisionConfig(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=24,
            num_attention_heads=16,
            patch_size=14,
        ),
        text=TextConfig(hidden_size=768, intermediate_size=3072, num_attention_heads=12),
        projection_dim=768,
    ),
    # transformers' openai/clip-vit-large-patch14-336: ViT-L/14's towers at 336 px (577 tokens).
    "vit_l14_336": ClipConfig(
        vision=VisionConfig(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=24,
            num_attention_heads=16,
            image_size=336,
            patch_size=14,
        ),
        text=TextConfig(hidden_size=768, intermediate_size=3072, num_attention_heads=12),
        projection_dim=768,
    ),
    "tiny": ClipConfig(
        vision=VisionConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=32,
            patch_size=8,
        ),
        text=TextConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
        ),
        projection_dim=16,
    ),
}


def preset(name: str) -> ClipConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown CLIP preset {name!r}; known: {sorted(PRESETS)}") from None
