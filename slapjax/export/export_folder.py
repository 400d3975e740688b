"""The export folder without a framework: its files, its checks, and the inputs' rules.

What both predictors of an export share, in numpy and PIL alone (no torch, no onnxruntime,
no JAX), so that `torch_predictor` and `onnx_predictor` read one folder the same way and
refuse the same inputs with the same messages:

* the folder: its file names, `check_export` (manifest.json: sizes and sha256 of every file
  a backend reads; `formats` says which backends the folder holds), `read_json`, `field`,
  `head_modes` and `check_preprocess` (head.json and preprocess.json, checked field by field);
* the inputs: `check_tasks` (a task empty once cleaned is refused, naming its position),
  `read_images` (paths, PIL images, uint8 arrays or tensors, lists of them), `square_crop`
  (CLIP's resize and centre crop), `task_grid` (`predict`'s tasks as one row per image);
* the outputs: `refuse_non_finite` (a `NonFiniteError` naming the first bad (image, task)
  pair), `moment_match` (a mixture's single region), `sorted_modes`, `with_mode_axis`.

A folder's manifest without "formats" is a torch export (every export before ONNX).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from slapjax import images as slap_images
from slapjax.clip import tokenizer as clip_tokenizer

FORMAT = "slapjax-export"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CLIP_DIR = "clip"
HEAD_WEIGHTS = "head.safetensors"
HEAD_JSON = "head.json"
PREPROCESS_JSON = "preprocess.json"
README = "README.md"
# Every file the predictor reads; the manifest must list each with its size and sha256.
REQUIRED_FILES = (
    f"{CLIP_DIR}/config.json",
    f"{CLIP_DIR}/model.safetensors",
    f"{CLIP_DIR}/tokenizer.json",
    f"{CLIP_DIR}/tokenizer_config.json",
    HEAD_WEIGHTS,
    HEAD_JSON,
    PREPROCESS_JSON,
)
# Shorter side to the model size with PIL bicubic, then a centre crop (CLIP's processor).
RESIZE_MODE = "shortest_side_bicubic_center_crop"
# The ONNX graphs (`python -m slapjax export --format onnx|both`) and what they need.
ONNX_DIR = "onnx"
ONNX_IMAGE = f"{ONNX_DIR}/image.onnx"
ONNX_TEXT = f"{ONNX_DIR}/text.onnx"
ONNX_JSON = f"{ONNX_DIR}/onnx.json"
ONNX_FILES = (ONNX_IMAGE, ONNX_TEXT, ONNX_JSON, HEAD_JSON, PREPROCESS_JSON)
# The graphs' input and output names, written by export_onnx and read by onnx_predictor.
IMAGE_INPUTS = ("pixel_values", "task_embeddings")
TEXT_INPUTS = ("input_ids",)
TEXT_OUTPUTS = ("text_embeddings",)


def image_outputs(modes: int) -> tuple[str, ...]:
    """image.onnx's outputs: the image embedding, then the head's regions (K > 1: modes)."""
    regions = ("mean", "sigma") if modes == 1 else ("weight", "mean", "sigma")
    return ("image_embeddings", *regions)


# The backends a folder can hold, and the files each one reads.
BACKEND_FILES = {"torch": REQUIRED_FILES, "onnx": ONNX_FILES}

# head.json of a mixture head (K > 1): its "mode_layout" must read exactly this.
MODE_LAYOUT = (
    "out(h).reshape(..., K, 5): [..., k, 0] logit, [..., k, 1:4] mean, [..., k, 4] raw sigma"
)
# head.json's "heading" (a run trained with `model.heading`): the layer "heading" beside "out",
# 3 outputs per region (per mode for K > 1). Exports without the field have no heading.
HEADING_LAYOUT = (
    "heading(h).reshape(..., K, 3) (K = 1: one region): [..., 0:2] the mean direction (x, y), "
    "normalised as (x, y) / sqrt(x^2 + y^2 + eps^2); [..., 2] kappa before the softplus"
)


class ExportError(ValueError):
    """An export folder is missing, incomplete or corrupted; the message names the file."""


class NonFiniteError(RuntimeError):
    """The model gave a NaN or infinite mean or sigma; `image` and `task` say for which pair."""

    def __init__(self, message: str, image: str, task: str):
        super().__init__(message)
        self.image = image
        self.task = task


# =============================================================================
# Reading and checking the folder
# =============================================================================


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def read_json(folder: Path, name: str) -> dict:
    path = folder / name
    if not path.is_file():
        raise ExportError(f"{path}: missing (not a complete slapjax export)")
    try:
        value = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(value, dict):
        raise ExportError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def field(spec: dict, key: str, kind, source: Path):
    """spec[key], checked to be of `kind` (a type or tuple of types)."""
    if key not in spec:
        raise ExportError(f"{source}: missing field {key!r}")
    value = spec[key]
    # bool is an int to Python, never to a config reader.
    if (isinstance(value, bool) and kind is not bool) or not isinstance(value, kind):
        raise ExportError(f"{source}: field {key!r} has a bad value {value!r}")
    return value


def check_export(folder, verify_checksums: bool = True, backend: str = "torch") -> dict:
    """Checks `folder` against its manifest for `backend` ("torch" or "onnx"): every file that
    backend reads is listed, present, of its size and (with `verify_checksums`) its sha256.

    Returns the manifest. Raises ExportError naming the file, or, for a folder written
    without that backend (its manifest's "formats"), saying which backend reads it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ExportError(f"{folder}: export folder does not exist")
    manifest = read_json(folder, MANIFEST)
    source = folder / MANIFEST
    if manifest.get("format") != FORMAT:
        raise ExportError(f"{source}: not a slapjax export (format {manifest.get('format')!r})")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise ExportError(
            f"{source}: format_version {version!r}, this predictor reads {FORMAT_VERSION}"
        )
    formats = manifest.get("formats", ["torch"])
    if not isinstance(formats, list) or not set(formats) <= set(BACKEND_FILES):
        raise ExportError(f"{source}: bad formats {formats!r} (known: {', '.join(BACKEND_FILES)})")
    if backend not in formats:
        other = {"torch": "--backend torch (slapjax.export.torch_predictor)",
                 "onnx": "--backend onnxruntime (slapjax.export.onnx_predictor)"}  # fmt: skip
        raise ExportError(
            f"{source}: this export holds the {' and '.join(formats)} format only, not "
            f"{backend}; read it with {other[formats[0]]}, or export it again with --format both"
        )
    files = field(manifest, "files", dict, source)
    for name in BACKEND_FILES[backend]:
        path = folder / name
        if name not in files:
            raise ExportError(f"{source}: does not list {name}")
        if not path.is_file():
            raise ExportError(f"{path}: missing (not a complete slapjax export)")
        entry = files[name]
        if not isinstance(entry, dict):
            raise ExportError(f"{source}: bad entry for {name}: {entry!r}")
        size = path.stat().st_size
        if size != entry.get("size"):
            raise ExportError(
                f"{path}: corrupted or incomplete ({size} bytes, the export wrote "
                f"{entry.get('size')})"
            )
        if verify_checksums and sha256_file(path) != entry.get("sha256"):
            raise ExportError(f"{path}: corrupted (sha256 differs from {MANIFEST})")
    return manifest


def head_modes(spec: dict, source: Path) -> int:
    """K from head.json's "modes" (1 when absent: every export before mixtures); K > 1 also
    needs its "mode_layout" to be `MODE_LAYOUT`, so another layout is refused, not misread."""
    if "modes" not in spec:
        return 1
    modes = field(spec, "modes", int, source)
    if modes < 1:
        raise ExportError(f"{source}: field 'modes' must be >= 1, got {modes}")
    if modes > 1 and field(spec, "mode_layout", str, source) != MODE_LAYOUT:
        raise ExportError(
            f"{source}: mode_layout {spec['mode_layout']!r}, this predictor reads {MODE_LAYOUT!r}"
        )
    return modes


def head_heading(spec: dict, source: Path) -> float | None:
    """head.json's "heading": None when absent (no heading: every export before headings),
    else the direction's eps; another layout is refused, not misread."""
    if "heading" not in spec:
        return None
    heading = spec["heading"]
    if not isinstance(heading, dict):
        raise ExportError(f"{source}: field 'heading' must be an object, got {heading!r}")
    if field(heading, "layout", str, source) != HEADING_LAYOUT:
        raise ExportError(
            f"{source}: heading layout {heading['layout']!r}, this predictor reads "
            f"{HEADING_LAYOUT!r}"
        )
    return float(field(heading, "eps", (int, float), source))


# =============================================================================
# Preprocessing
# =============================================================================


def clean_text(text: str) -> str:
    """The trainer tokenizer's cleaning: ftfy, HTML entities twice, whitespace, lower case."""
    return clip_tokenizer.clean(text)


def check_tasks(tasks: Sequence[str], name: str = "tasks") -> list[str]:
    """`tasks` as strings; ValueError naming `name[i]` for one that is empty once cleaned.

    Empty means no text left for the tokenizer ("", spaces, "&nbsp;"): the tower would embed
    the start and end tokens alone and the head would still answer a confident region.
    """
    tasks = [str(t) for t in tasks]
    for i, task in enumerate(tasks):
        if _is_blank(task):
            raise ValueError(
                f"{name}[{i}]: empty or only whitespace ({task!r}); a task must be some text"
            )
    return tasks


@functools.lru_cache(maxsize=1 << 14)
def _is_blank(text: str) -> bool:
    # Cached: a service asks the same tasks again and again, and ftfy takes tens of us.
    return not clean_text(text)


def as_arrays(images) -> list[np.ndarray]:
    """Images in any accepted form -> list of uint8 [H, W, 3] arrays."""
    return [array for array, _ in read_images(images)]


def read_images(images) -> list[tuple[np.ndarray, str | None]]:
    """Images in any accepted form -> (uint8 [H, W, 3] array, path or None) per image."""
    if isinstance(images, (str, Path)):
        with Image.open(images) as image:
            return [(slap_images.rgb8(image), str(images))]
    if isinstance(images, Image.Image):
        return [(slap_images.rgb8(images), None)]
    if type(images).__module__.startswith("torch"):  # a torch.Tensor, without importing torch
        images = images.detach().cpu().numpy()
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8 or images.ndim not in (3, 4) or images.shape[-1] != 3:
            raise ValueError(
                f"images must be uint8 [H, W, 3] or [B, H, W, 3], got {images.dtype} {images.shape}"
            )
        return [(images, None)] if images.ndim == 3 else [(a, None) for a in images]
    if isinstance(images, Sequence) and len(images) > 0:
        return [pair for image in images for pair in read_images(image)]
    raise TypeError(
        "images must be a path, a PIL image, a uint8 array or tensor, or a non-empty list of "
        f"those; got {type(images).__name__}"
    )


def square_crop(array: np.ndarray, size: int) -> np.ndarray:
    """CLIP's resize (shorter side to `size`, PIL bicubic) and centre crop, in uint8.

    An image already `size` x `size` comes back untouched.
    """
    height, width = array.shape[:2]
    if (height, width) == (size, size):
        return array
    short, long = min(height, width), max(height, width)
    new_long = int(size * long / short)
    new_size = (size, new_long) if width <= height else (new_long, size)  # PIL: (w, h)
    image = Image.fromarray(array)
    if new_size != image.size:
        image = image.resize(new_size, resample=Image.Resampling.BICUBIC)
    array = np.asarray(image)
    top, left = (array.shape[0] - size) // 2, (array.shape[1] - size) // 2
    return array[top : top + size, left : left + size]


def task_grid(tasks, batch: int) -> list[list[str]]:
    if isinstance(tasks, str):
        tasks = [tasks]
    tasks = list(tasks)
    if not tasks:
        raise ValueError("predict needs at least one task string")
    if all(isinstance(t, str) for t in tasks):
        return [check_tasks(tasks)] * batch
    if len(tasks) != batch or any(isinstance(t, str) or not t for t in tasks):
        raise ValueError(
            f"tasks must be a list of strings or {batch} non-empty lists (one per image)"
        )
    rows = [check_tasks(row, f"tasks[{b}]") for b, row in enumerate(tasks)]
    if len({len(r) for r in rows}) != 1:
        raise ValueError(
            f"every image needs the same number of tasks, got {[len(r) for r in rows]}"
        )
    return rows


def check_preprocess(pre: dict, source: Path) -> None:
    size = field(pre, "image_size", int, source)
    resize = field(pre, "resize", str, source)
    if resize != RESIZE_MODE:
        raise ExportError(f"{source}: resize {resize!r}, this predictor does {RESIZE_MODE!r}")
    if size <= 0:
        raise ExportError(f"{source}: field 'image_size' must be positive, got {size}")
    for key in ("mean", "std"):
        value = field(pre, key, list, source)
        if len(value) != 3 or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in value
        ):
            raise ExportError(f"{source}: field {key!r} must be 3 numbers, got {value!r}")
    if any(v <= 0 for v in pre["std"]):
        raise ExportError(f"{source}: field 'std' must be positive, got {pre['std']!r}")
    field(field(pre, "text", dict, source), "context_length", int, source)
    embeddings = field(pre, "embeddings", dict, source)
    if field(embeddings, "l2_normalize", bool, source) is not True:
        raise ExportError(f"{source}: this predictor needs embeddings.l2_normalize = true")
    field(embeddings, "eps", (int, float), source)


# =============================================================================
# Outputs
# =============================================================================


def sorted_modes(weight, mean, sigma) -> list[tuple[float, np.ndarray, float]]:
    """One pair's modes (weight [K], mean [K, 3], sigma [K]) as tuples, heaviest first."""
    order = np.argsort(-np.asarray(weight), kind="stable")
    return [(float(weight[k]), np.asarray(mean[k]), float(sigma[k])) for k in order]


def refuse_non_finite(out: tuple, rows: list[list[str]], paths: list[str | None]) -> None:
    """NonFiniteError naming the first (image, task) pair with a region that is not finite.

    `out`: the head's (mean, sigma) or, for a mixture, (weight, mean, sigma). `rows[b]` are
    image b's tasks (columns past its length are padding and are not looked at).
    """
    out = tuple(np.asarray(value) for value in out)
    sigma = out[-1]
    shape = tuple(sigma.shape[:2])
    finite = np.ones(shape, dtype=bool)  # [B, T]
    for value in out:
        finite &= np.isfinite(value).reshape(*shape, -1).all(axis=-1)
    if bool(finite.all()):
        return
    bad = [(b, t) for b, row in enumerate(rows) for t in range(len(row)) if not finite[b, t]]
    if not bad:
        return
    b, t = bad[0]
    image = f"image {b}" + (f" ({paths[b]})" if paths[b] else "")
    if len(out) == 2:
        values = ", ".join(f"{float(v):.3g}" for v in out[0][b, t])
        region = f"mean [{values}], sigma {float(sigma[b, t]):.3g}"
    else:
        region = "; ".join(
            f"mode {k}: weight {float(w):.3g}, mean [{', '.join(f'{float(v):.3g}' for v in m)}]"
            f", sigma {float(s):.3g}"
            for k, (w, m, s) in enumerate(zip(*(o[b, t] for o in out), strict=True))
        )
    raise NonFiniteError(
        f"{image}, task {rows[b][t]!r}: the model gave a non-finite region ({region}); "
        f"{len(bad)} of {sum(map(len, rows))} "
        "(image, task) pairs are non-finite, none is returned",
        image=image,
        task=rows[b][t],
    )


def with_mode_axis(out: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """The head's outputs as (weight [.., K], mean [.., K, 3], sigma [.., K]) for every K."""
    if len(out) == 3:
        return out
    mean, sigma = out
    return np.ones_like(sigma)[..., None], mean[..., None, :], sigma[..., None]


def moment_match(weight, mean, sigma) -> tuple[np.ndarray, np.ndarray]:
    """A mixture's single isotropic region, in numpy (float32 in, float32 out): weight
    [..., K], mean [..., K, 3], sigma [..., K] -> mean [..., 3], sigma [...], the rule of
    `torch_predictor.moment_match` (sigma^2 = sum_k w_k (sigma_k^2 + |mean_k,xy - mean_xy|^2
    / 2)).
    """
    centre = (weight[..., None] * mean).sum(axis=-2)
    offset = mean[..., :2] - centre[..., None, :2]
    variance = (weight * (sigma**2 + 0.5 * (offset**2).sum(axis=-1))).sum(axis=-1)
    return centre, np.sqrt(variance)
