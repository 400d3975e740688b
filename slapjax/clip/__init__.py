"""CLIP (ViT image tower E_V, causal text tower E_L) in Flax, loadable from real checkpoints.

    config, params = slapjax.clip.load("path/to/hf_folder_or_openai.pt")
    pixels = slapjax.clip.preprocess_images(uint8_images, config.vision.image_size)
    e_v = slapjax.clip.encode_image(params, config, pixels)         # (B, projection_dim)
    e_l = slapjax.clip.encode_text(params, config, slapjax.clip.tokenize(["turn on the stove"]))
    slapjax.clip.save_hf(config, params, "out/clip")               # transformers-loadable

Scanned towers read and write the same files: `load(path, scan_layers=True)` stacks each
encoder's layers (`stack_layers` / `unstack_layers` convert in memory), and `save_hf` unstacks.

Modules: `config` (ClipConfig, presets), `model` (towers, encode_*), `checkpoint` (load,
save_hf), `preprocess` (images), `tokenizer` (BPE), `contrastive` (pretraining loss/step).
Importing this package does not import torch.
"""

from slapjax.clip.checkpoint import (
    CheckpointError,
    hf_state_dict,
    load,
    params_from_hf_state_dict,
    save_hf,
)
from slapjax.clip.config import PRESETS, ClipConfig, TextConfig, VisionConfig, preset
from slapjax.clip.contrastive import (
    TrainState,
    clip_logits,
    contrastive_loss,
    init_train_state,
    make_train_step,
)
from slapjax.clip.model import (
    REMAT_POLICIES,
    count_params,
    encode_image,
    encode_text,
    init_params,
    param_counts,
    param_shapes,
    stack_layers,
    unstack_layers,
)
from slapjax.clip.preprocess import CLIP_MEAN, CLIP_STD, preprocess_images
from slapjax.clip.tokenizer import CONTEXT_LENGTH, Tokenizer, tokenize

__all__ = [
    "CLIP_MEAN",
    "CLIP_STD",
    "CONTEXT_LENGTH",
    "PRESETS",
    "REMAT_POLICIES",
    "CheckpointError",
    "ClipConfig",
    "TextConfig",
    "Tokenizer",
    "TrainState",
    "VisionConfig",
    "clip_logits",
    "contrastive_loss",
    "count_params",
    "encode_image",
    "encode_text",
    "hf_state_dict",
    "init_params",
    "init_train_state",
    "load",
    "make_train_step",
    "param_counts",
    "param_shapes",
    "params_from_hf_state_dict",
    "preprocess_images",
    "preset",
    "save_hf",
    "stack_layers",
    "tokenize",
    "unstack_layers",
]
