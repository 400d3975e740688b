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
Importing this package imports neither JAX nor torch: each name below loads its module on
first use (as do the modules themselves, `slapjax.clip.model`), so the JAX-free users of one
module, the torch predictor's `from slapjax.clip import tokenizer`, load that module alone.
"""

from __future__ import annotations

from slapjax import lazy

_LAZY = {
    "CheckpointError": "slapjax.clip.checkpoint",
    "hf_state_dict": "slapjax.clip.checkpoint",
    "load": "slapjax.clip.checkpoint",
    "params_from_hf_state_dict": "slapjax.clip.checkpoint",
    "save_hf": "slapjax.clip.checkpoint",
    "PRESETS": "slapjax.clip.config",
    "ClipConfig": "slapjax.clip.config",
    "TextConfig": "slapjax.clip.config",
    "VisionConfig": "slapjax.clip.config",
    "preset": "slapjax.clip.config",
    "TrainState": "slapjax.clip.contrastive",
    "clip_logits": "slapjax.clip.contrastive",
    "contrastive_loss": "slapjax.clip.contrastive",
    "init_train_state": "slapjax.clip.contrastive",
    "make_train_step": "slapjax.clip.contrastive",
    "REMAT_POLICIES": "slapjax.clip.model",
    "count_params": "slapjax.clip.model",
    "encode_image": "slapjax.clip.model",
    "encode_text": "slapjax.clip.model",
    "init_params": "slapjax.clip.model",
    "param_counts": "slapjax.clip.model",
    "param_shapes": "slapjax.clip.model",
    "stack_layers": "slapjax.clip.model",
    "unstack_layers": "slapjax.clip.model",
    "CLIP_MEAN": "slapjax.clip.preprocess",
    "CLIP_STD": "slapjax.clip.preprocess",
    "preprocess_images": "slapjax.clip.preprocess",
    "CONTEXT_LENGTH": "slapjax.clip.tokenizer",
    "Tokenizer": "slapjax.clip.tokenizer",
    "tokenize": "slapjax.clip.tokenizer",
}

__all__ = sorted(_LAZY)

__getattr__, __dir__ = lazy.attach(__name__, _LAZY, submodules=True)
