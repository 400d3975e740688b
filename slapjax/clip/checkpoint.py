"""Reading and writing real CLIP checkpoints.

`load(path)` -> `(ClipConfig, params)` reads:

* a Hugging Face folder: `config.json` plus `model.safetensors` (preferred),
  `model.safetensors.index.json` (sharded), `pytorch_model.bin` or its index;
* a single weights file in transformers naming, with `config.json` beside it;
* an OpenAI-layout state dict (OpenAI's release files, open_clip's ViT checkpoints) as
  `.safetensors`, a torch pickle, or OpenAI's TorchScript archive. The architecture is read off
  the tensor shapes; the number of heads is width / 64 (true of every released CLIP) and the
  activation is QuickGELU unless `hidden_act` says otherwise (open_clip's LAION models use
  "gelu").

Torch pickles are opened with `torch.load(..., weights_only=True)`, which refuses arbitrary
Python objects. OpenAI's TorchScript archives cannot be read that way; they go through
`torch.jit.load`, whose restricted unpickler also builds no arbitrary objects. torch is
imported only for those two formats.

`save_hf(config, params, folder)` writes `config.json` + `model.safetensors` that
`transformers.CLIPModel.from_pretrained(folder)` loads with no missing or unexpected keys. It
writes a temporary sibling folder and renames it into place, so a crash never leaves a
half-written checkpoint at `folder`.

Every problem with a checkpoint (missing, unexpected or mis-shaped tensors, a file that is not
a CLIP checkpoint) raises one `CheckpointError` that names the file and every offending tensor.

Conversion rule between the Flax tree and transformers names: `a/layers_3/b/kernel` <->
`a.layers.3.b.weight`, Dense kernels transposed, the patch-embedding Conv kernel permuted
(kh, kw, in, out) <-> (out, in, kh, kw), LayerNorm `scale` and Embed `embedding` <-> `weight`.

Files are always per layer. For a config with `scan_layers` (or `load(..., scan_layers=True)`)
the params are stacked after reading (`model.stack_layers`) and unstacked before writing, so a
scanned model reads and writes the same files, tensor for tensor.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from flax import traverse_util

from slapjax import files
from slapjax.clip.config import ClipConfig, TextConfig, VisionConfig
from slapjax.clip.model import param_shapes, stack_layers, unstack_layers


class CheckpointError(ValueError):
    """A checkpoint that cannot be read as CLIP; the message names the file and tensors."""


# transformers buffers that older checkpoints saved and that carry no weights.
_IGNORED_HF = re.compile(r"^(vision_model|text_model)\.embeddings\.position_ids$")

# ------------------------------------------------------------------ Flax <-> transformers names


def _hf_name(path: tuple[str, ...]) -> tuple[str, str]:
    """Flax path -> (transformers tensor name, how the array is laid out differently)."""
    parts = []
    for part in path[:-1]:
        match = re.fullmatch(r"layers_(\d+)", part)
        parts += ["layers", match.group(1)] if match else [part]
    leaf = path[-1]
    if leaf == "kernel":
        kind = "conv" if path[-2] == "patch_embedding" else "dense"
        return ".".join([*parts, "weight"]), kind
    if leaf in ("scale", "embedding"):
        return ".".join([*parts, "weight"]), "same"
    return ".".join([*parts, leaf]), "same"


def _to_hf(array: np.ndarray, kind: str) -> np.ndarray:
    if kind == "dense":  # Flax (in, out) -> torch Linear (out, in)
        return array.T
    if kind == "conv":  # Flax (kh, kw, in, out) -> torch Conv2d (out, in, kh, kw)
        return array.transpose(3, 2, 0, 1)
    return array


def _from_hf(array: np.ndarray, kind: str) -> np.ndarray:
    if kind == "dense":
        return array.T
    if kind == "conv":
        return array.transpose(2, 3, 1, 0)
    return array


def _expected(config: ClipConfig) -> dict[str, tuple[tuple[str, ...], str, tuple[int, ...]]]:
    """transformers name -> (Flax path, layout kind, transformers shape) for `config`.

    Paths are those of the per-layer form, which is how every file is laid out.
    """
    per_layer = config.replace(scan_layers=False, remat="none")
    out = {}
    for path, leaf in traverse_util.flatten_dict(param_shapes(per_layer)).items():
        name, kind = _hf_name(path)
        shape = _to_hf(np.empty(leaf.shape, np.bool_), kind).shape
        out[name] = (path, kind, shape)
    return out


def hf_state_dict(config: ClipConfig, params: Mapping) -> dict[str, np.ndarray]:
    """params -> transformers-named float32 numpy arrays (what `save_hf` writes)."""
    expected = _expected(config)
    if config.scan_layers:
        params = unstack_layers(dict(params), config)
    flat = traverse_util.flatten_dict(dict(params))
    tensors, problems = {}, _Problems()
    for name, (path, kind, shape) in expected.items():
        if path not in flat:
            problems.missing.append("/".join(path))
            continue
        # np.array, not ascontiguousarray, which turns 0-d arrays (logit_scale) into 1-d.
        array = np.array(_to_hf(np.asarray(flat[path], np.float32), kind), order="C")
        if array.shape != shape:
            problems.shape.append(f"{'/'.join(path)}: expected {shape}, got {array.shape}")
        tensors[name] = array
    known = {path for path, _, _ in expected.values()}
    problems.unexpected += ["/".join(p) for p in flat if p not in known]
    problems.raise_if_any("params do not match the CLIP config")
    return tensors


def params_from_hf_state_dict(
    config: ClipConfig,
    tensors: Mapping[str, np.ndarray],
    source: str = "state dict",
    origin: Mapping[str, str] | None = None,
) -> dict:
    """transformers-named arrays -> params, checking names and shapes against `config`.

    The params are stacked (`encoder/layers`) when `config.scan_layers` asks for it. `origin`
    maps a transformers name to the name it was read under, for error messages about converted
    (OpenAI) checkpoints.
    """
    origin = origin or {}
    expected = _expected(config)
    problems = _Problems()
    flat = {}
    for name, (path, kind, shape) in expected.items():
        if name not in tensors:
            problems.missing.append(origin.get(name, name))
            continue
        array = np.asarray(tensors[name])
        if array.shape != shape:
            shown = f"{name} (from {origin[name]})" if name in origin else name
            problems.shape.append(f"{shown}: expected {shape}, got {array.shape}")
            continue
        flat[path] = _from_hf(array, kind)
    problems.unexpected += [
        origin.get(n, n) for n in tensors if n not in expected and not _IGNORED_HF.match(n)
    ]
    problems.raise_if_any(f"{source}: does not match the CLIP config")
    params = traverse_util.unflatten_dict(flat)
    return stack_layers(params, config) if config.scan_layers else params


class _Problems:
    def __init__(self):
        self.missing: list[str] = []
        self.unexpected: list[str] = []
        self.shape: list[str] = []

    def raise_if_any(self, what: str) -> None:
        lines = []
        for label, names in (
            ("missing", self.missing),
            ("unexpected", self.unexpected),
            ("wrong shape", self.shape),
        ):
            if names:
                lines.append(f"  {label} ({len(names)}): " + ", ".join(sorted(names)))
        if lines:
            raise CheckpointError(what + ":\n" + "\n".join(lines))


# ---------------------------------------------------------------------------------- OpenAI

# OpenAI name (inside one residual block) -> transformers name (inside `encoder.layers.N`).
# `attn.in_proj_*` is the q, k, v projections stacked on the output axis.
_OPENAI_BLOCK = {
    "ln_1.weight": "layer_norm1.weight",
    "ln_1.bias": "layer_norm1.bias",
    "attn.in_proj_weight": "self_attn.{}_proj.weight",
    "attn.in_proj_bias": "self_attn.{}_proj.bias",
    "attn.out_proj.weight": "self_attn.out_proj.weight",
    "attn.out_proj.bias": "self_attn.out_proj.bias",
    "ln_2.weight": "layer_norm2.weight",
    "ln_2.bias": "layer_norm2.bias",
    "mlp.c_fc.weight": "mlp.fc1.weight",
    "mlp.c_fc.bias": "mlp.fc1.bias",
    "mlp.c_proj.weight": "mlp.fc2.weight",
    "mlp.c_proj.bias": "mlp.fc2.bias",
}

# OpenAI name -> (transformers name, transpose?). OpenAI's projections are applied as
# `x @ proj`, transformers' as a Linear, hence the transposes.
_OPENAI_TOP = {
    "visual.class_embedding": ("vision_model.embeddings.class_embedding", False),
    "visual.positional_embedding": ("vision_model.embeddings.position_embedding.weight", False),
    "visual.conv1.weight": ("vision_model.embeddings.patch_embedding.weight", False),
    "visual.ln_pre.weight": ("vision_model.pre_layrnorm.weight", False),
    "visual.ln_pre.bias": ("vision_model.pre_layrnorm.bias", False),
    "visual.ln_post.weight": ("vision_model.post_layernorm.weight", False),
    "visual.ln_post.bias": ("vision_model.post_layernorm.bias", False),
    "visual.proj": ("visual_projection.weight", True),
    "token_embedding.weight": ("text_model.embeddings.token_embedding.weight", False),
    "positional_embedding": ("text_model.embeddings.position_embedding.weight", False),
    "ln_final.weight": ("text_model.final_layer_norm.weight", False),
    "ln_final.bias": ("text_model.final_layer_norm.bias", False),
    "text_projection": ("text_projection.weight", True),
    "logit_scale": ("logit_scale", False),
}

# Non-weight entries of OpenAI's files (hyperparameters stored as tensors, a cached mask).
_IGNORED_OPENAI = re.compile(r"^(input_resolution|context_length|vocab_size|(.*\.)?attn_mask)$")


def _openai_to_hf(
    tensors: Mapping[str, np.ndarray], source: str, hidden_act: str
) -> tuple[ClipConfig, dict[str, np.ndarray], dict[str, str]]:
    if any(k.startswith("visual.layer1.") for k in tensors):
        raise CheckpointError(
            f"{source}: a ResNet image tower (OpenAI RN50 family); only ViT CLIPs are supported"
        )
    needed = [
        "visual.conv1.weight",
        "visual.positional_embedding",
        "visual.transformer.resblocks.0.mlp.c_fc.weight",
        "token_embedding.weight",
        "positional_embedding",
        "transformer.resblocks.0.mlp.c_fc.weight",
        "text_projection",
    ]
    absent = [k for k in needed if k not in tensors]
    if absent:
        raise CheckpointError(
            f"{source}: OpenAI-layout CLIP checkpoint is missing ({len(absent)}): "
            + ", ".join(absent)
        )

    def layers(prefix: str) -> int:
        pattern = re.compile(re.escape(prefix) + r"(\d+)\.")
        return 1 + max(int(m.group(1)) for k in tensors if (m := pattern.match(k)))

    conv = tensors["visual.conv1.weight"]
    width, patch = conv.shape[0], conv.shape[-1]
    grid = int(round((tensors["visual.positional_embedding"].shape[0] - 1) ** 0.5))
    text_width = tensors["token_embedding.weight"].shape[1]
    config = ClipConfig(
        vision=VisionConfig(
            hidden_size=width,
            intermediate_size=tensors["visual.transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
            num_hidden_layers=layers("visual.transformer.resblocks."),
            num_attention_heads=max(1, width // 64),
            image_size=patch * grid,
            patch_size=patch,
            num_channels=conv.shape[1],
            hidden_act=hidden_act,
        ),
        text=TextConfig(
            vocab_size=tensors["token_embedding.weight"].shape[0],
            hidden_size=text_width,
            intermediate_size=tensors["transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
            num_hidden_layers=layers("transformer.resblocks."),
            num_attention_heads=max(1, text_width // 64),
            max_position_embeddings=tensors["positional_embedding"].shape[0],
            hidden_act=hidden_act,
        ),
        projection_dim=tensors["text_projection"].shape[1],
    )
    config.validate()

    renames = dict(_OPENAI_TOP)
    for tower, hf_tower, n in (
        ("visual.transformer", "vision_model", config.vision.num_hidden_layers),
        ("transformer", "text_model", config.text.num_hidden_layers),
    ):
        for i in range(n):
            for src, dst in _OPENAI_BLOCK.items():
                renames[f"{tower}.resblocks.{i}.{src}"] = (
                    f"{hf_tower}.encoder.layers.{i}.{dst}",
                    False,
                )

    out, origin, missing = {}, {}, []
    for src, (dst, transpose) in renames.items():
        if src not in tensors:
            missing.append(src)
            continue
        array = tensors[src]
        if "{}" in dst:
            if array.shape[0] % 3:
                raise CheckpointError(f"{source}: {src} has shape {array.shape}, not 3 stacked")
            for part, chunk in zip("qkv", np.split(array, 3, axis=0), strict=True):
                out[dst.format(part)] = chunk
                origin[dst.format(part)] = src
        else:
            out[dst] = array.T if transpose else array
            origin[dst] = src
    problems = _Problems()
    problems.missing = missing
    problems.unexpected = [k for k in tensors if k not in renames and not _IGNORED_OPENAI.match(k)]
    problems.raise_if_any(f"{source}: does not match an OpenAI-layout CLIP")
    return config, out, origin


# ---------------------------------------------------------------------------------- reading


def _read_safetensors(file: Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(file), framework="numpy") as f:
            return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{file}: not a readable safetensors file ({e})") from None


def _read_torch(file: Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ImportError:
        raise CheckpointError(
            f"{file}: reading torch pickles needs torch; convert it to safetensors"
        ) from None
    if zipfile.is_zipfile(file):
        with zipfile.ZipFile(file) as z:
            torchscript = any(n.endswith("/constants.pkl") for n in z.namelist())
    else:
        torchscript = False
    try:
        if torchscript:
            obj = torch.jit.load(str(file), map_location="cpu").state_dict()
        else:
            obj = torch.load(str(file), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for foreign or corrupt files
        raise CheckpointError(
            f"{file}: not a loadable PyTorch state dict ({type(e).__name__}: {e})"
        ) from None
    # Training checkpoints nest the weights (open_clip: {'state_dict': ..., 'epoch': ...}).
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{file}: holds a {type(obj).__name__}, not a state dict")
    if obj and all(k.startswith("module.") for k in obj):  # saved from DistributedDataParallel
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    out = {}
    for name, value in obj.items():
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu()
            # numpy has no bfloat16.
            if value.dtype == torch.bfloat16:
                value = value.float()
            out[name] = value.numpy()
        elif not _IGNORED_OPENAI.match(str(name)):
            raise CheckpointError(
                f"{file}: entry {name!r} is a {type(value).__name__}, not a tensor"
            )
    return out


def _read_weights(file: Path) -> dict[str, np.ndarray]:
    if not file.is_file():
        raise CheckpointError(f"{file}: no such file")
    if file.name.endswith(".index.json"):
        try:
            weight_map = json.loads(file.read_text())["weight_map"]
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{file}: not a sharded-checkpoint index ({e})") from None
        tensors = {}
        for shard in sorted(set(weight_map.values())):
            tensors.update(_read_weights(file.parent / shard))
        return tensors
    if file.suffix == ".safetensors":
        return _read_safetensors(file)
    return _read_torch(file)


_HF_WEIGHTS = (
    "model.safetensors",
    "model.safetensors.index.json",
    "pytorch_model.bin",
    "pytorch_model.bin.index.json",
)


def _read_config(file: Path) -> ClipConfig:
    try:
        return ClipConfig.from_hf(json.loads(file.read_text()))
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{file}: not a CLIP config.json ({e})") from None


def load(
    path: str | os.PathLike,
    *,
    dtype=np.float32,
    hidden_act: str = "quick_gelu",
    scan_layers: bool = False,
) -> tuple[ClipConfig, dict]:
    """Reads a CLIP checkpoint (see the module docstring) -> (config, params as numpy arrays).

    dtype: floating tensors are cast to it (checkpoints in float16 become float32 by default).
    It is the storage dtype of the params, not the compute dtype `ClipConfig.dtype`.
    hidden_act: the activation for OpenAI-layout files, whose weights do not record it.
    scan_layers: return a config with `scan_layers=True` and its stacked params.
    """
    path = Path(path)
    if path.is_dir():
        config_file = path / "config.json"
        if not config_file.is_file():
            raise CheckpointError(f"{path}: no config.json; not a Hugging Face CLIP folder")
        config = _read_config(config_file)
        weights = next((path / n for n in _HF_WEIGHTS if (path / n).is_file()), None)
        if weights is None:
            raise CheckpointError(f"{path}: no weights file (looked for {', '.join(_HF_WEIGHTS)})")
        tensors = _read_weights(weights)
        layout = _layout(tensors, weights)
        origin = None
        if layout == "openai":
            _, tensors, origin = _openai_to_hf(tensors, str(weights), hidden_act)
    elif path.is_file():
        weights = path
        tensors = _read_weights(path)
        if _layout(tensors, path) == "openai":
            config, tensors, origin = _openai_to_hf(tensors, str(path), hidden_act)
        else:
            config_file = path.parent / "config.json"
            if not config_file.is_file():
                raise CheckpointError(
                    f"{path}: transformers-named weights need a config.json beside them"
                )
            config, origin = _read_config(config_file), None
    else:
        raise CheckpointError(f"{path}: no such file or folder")
    # Everything but integer/bool tensors is a weight (bfloat16 from ml_dtypes is not
    # np.floating, hence the negative test).
    tensors = {
        k: v if np.issubdtype(v.dtype, np.integer) or v.dtype == np.bool_ else v.astype(dtype)
        for k, v in tensors.items()
    }
    config = config.replace(scan_layers=scan_layers)
    return config, params_from_hf_state_dict(config, tensors, str(weights), origin)


def _layout(tensors: Mapping[str, np.ndarray], file: Path) -> str:
    if any(k.startswith(("vision_model.", "text_model.")) for k in tensors):
        return "hf"
    if any(k.startswith("visual.") for k in tensors):
        return "openai"
    sample = ", ".join(sorted(tensors)[:5]) or "no tensors"
    raise CheckpointError(
        f"{file}: not a CLIP checkpoint (no vision_model.* or visual.* tensors; found {sample})"
    )


# ---------------------------------------------------------------------------------- writing


def save_hf(config: ClipConfig, params: Mapping, folder: str | os.PathLike) -> Path:
    """Writes `folder` as a transformers CLIPModel checkpoint (config.json, model.safetensors).

    An existing `folder` is replaced. The checkpoint is written to a temporary sibling first and
    renamed into place, so `folder` is never seen half-written.
    """
    from safetensors.numpy import save_file

    tensors = hf_state_dict(config, params)
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise CheckpointError(f"{folder}: exists and is not a folder")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    try:
        (tmp / "config.json").write_text(json.dumps(config.to_hf(), indent=2) + "\n")
        # transformers checks this metadata to know the layout is torch's.
        save_file(tensors, str(tmp / "model.safetensors"), metadata={"format": "pt"})
        files.open_permissions(tmp)  # mkdtemp made it private
        if folder.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old-", dir=folder.parent))
            os.replace(folder, old / folder.name)
            os.replace(tmp, folder)
            shutil.rmtree(old)
        else:
            os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
