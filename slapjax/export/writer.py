"""Writes a trained run as an export folder for the PyTorch service (the JAX side).

    summary = export_run("runs/smoke", "runs/smoke/export", step=None)
    summary = write_export(Run(config, clip_config, params), "some/export")   # no run folder

The folder (see `slapjax.export`) is built in a temporary sibling, checked, and renamed into
place, so `out` is either the old export, the new one, or absent: never half written. By
default the check loads the new folder with the torch predictor and compares it with the JAX
model on random images and a few task strings (tolerance 1e-4 on embeddings, means in metres
and sigma; for a mixture head every mode's weight, mean and sigma); a failed check leaves
no folder.

`format` ("torch", the default; "onnx"; "both") says what the folder holds: "torch" is the
folder above, byte for byte what it always was; "onnx" adds onnx/image.onnx, onnx/text.onnx
and onnx/onnx.json (`slapjax.export.export_onnx`: PyTorch's ONNX exporter run on the torch
predictor's own modules, each graph checked with onnx.checker) and drops the torch weights
(clip/, head.safetensors), so nothing is stored twice; "both" keeps both. Before the folder
is renamed into place, the torch predictor is checked against JAX as above and, for "onnx"
and "both", so is the onnxruntime predictor (`slapjax.export.onnx_predictor`), on the same
images and tasks, to the same tolerance. The manifest of an ONNX folder lists its "formats".

A mixture head (`model.modes` = K > 1) is written with `"modes": K` and `"mode_layout"`
(`torch_predictor.MODE_LAYOUT`) in head.json and a K * 5-output `out` layer. A K = 1 head
gets neither field and today's 4 outputs, so its folder is byte for byte what it was and
every earlier reader reads it (readers take a head.json without "modes" as K = 1).

A head with a heading (`model.heading`) is written with `"heading"` in head.json (its layout,
`export_folder.HEADING_LAYOUT`, and eps) and its Linear `heading` in head.safetensors; the
check compares the torch predictor's heading with JAX's too (mean yaw and kappa). A head
without one gets neither, so its folder is byte for byte what it was. The ONNX graphs do not
carry a heading yet: a heading run exports as "torch" only (ExportError otherwise).

Conversions (Flax -> torch), one line each in `head_tensors`: a Dense kernel [in, out] becomes
a Linear weight [out, in]; a LayerNorm scale becomes its weight. The CLIP towers go through
`slapjax.clip.save_hf`, whose names are transformers' own.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from slapjax import checkpoints
from slapjax import clip as clip_lib
from slapjax import files as files_lib
from slapjax import model as model_lib
from slapjax.clip import tokenizer as clip_tokenizer
from slapjax.export import export_folder
from slapjax.export import torch_predictor as tp
from slapjax.export.torch_predictor import ExportError
from slapjax.run import Run, RunError

VERIFY_TASKS = ("turn on the stove", "wash the dishes in the sink", "Open the fridge.")
# --format -> the backends the folder holds (manifest.json's "formats").
FORMATS = {"torch": ("torch",), "onnx": ("onnx",), "both": ("torch", "onnx")}


# =============================================================================
# The pieces of the folder
# =============================================================================


def head_tensors(head_params, depth: int) -> dict[str, np.ndarray]:
    """Flax head params -> torch-named float32 tensors (Linear weight [out, in])."""
    dense = ["in_image", "in_text", *[f"dense_{i}" for i in range(1, depth - 1)], "out"]
    if "heading" in head_params:  # model.heading: the Linear beside `out`
        dense.append("heading")
    norms = [f"norm_{i}" for i in range(depth - 1)]
    unknown = sorted(set(head_params) - set(dense) - set(norms))
    if unknown:
        raise ExportError(f"the head has layers the exporter does not know: {unknown}")
    out = {}
    for name in dense:
        out[f"{name}.weight"] = np.asarray(head_params[name]["kernel"], np.float32).T
        if "bias" in head_params[name]:
            out[f"{name}.bias"] = np.asarray(head_params[name]["bias"], np.float32)
    for name in norms:
        out[f"{name}.weight"] = np.asarray(head_params[name]["scale"], np.float32)
        out[f"{name}.bias"] = np.asarray(head_params[name]["bias"], np.float32)
    # Contiguous copies: safetensors writes raw buffers.
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def head_spec(config, clip_config, source: dict) -> dict:
    """head.json: what the torch side needs to rebuild A_theta, and its conventions."""
    dim, width, depth = (
        clip_config.projection_dim,
        int(config.model.head_width),
        int(config.model.head_depth),
    )
    modes = model_lib.config_modes(config)
    outputs = 4 if modes == 1 else 5 * modes
    layers = [
        dict(name="in_image", type="linear", input="e_v", in_features=dim, out_features=width,
             bias=True),
        dict(name="in_text", type="linear", input="e_l", in_features=dim, out_features=width,
             bias=False),
        dict(name="norm_0", type="layer_norm", features=width),
    ]  # fmt: skip
    for i in range(1, depth - 1):
        layers += [
            dict(name=f"dense_{i}", type="linear", in_features=width, out_features=width,
                 bias=True),
            dict(name=f"norm_{i}", type="layer_norm", features=width),
        ]  # fmt: skip
    layers.append(
        dict(name="out", type="linear", in_features=width, out_features=outputs, bias=True)
    )
    spec = {
        "format": "slapjax-head",
        "embedding_dim": dim,
        "width": width,
        "depth": depth,
        "sigma_min": float(config.model.sigma_min),
        "activation": "gelu_tanh",
        "activation_note": "GELU, tanh approximation: torch.nn.functional.gelu(x, "
        "approximate='tanh') (flax.linen.gelu's default)",
        "layer_norm_eps": model_lib.HEAD_LAYER_NORM_EPS,
        "layers": layers,
        "weight_layout": "torch: Linear weight [out_features, in_features], bias [out]; "
        "LayerNorm weight (scale) and bias [features]",
        "inputs": "e_v [B, D] image and e_l [B, T, D] text embeddings, each L2-normalised "
        "(preprocess.json: embeddings)",
        "forward": [
            "h = in_image(e_v)[:, None, :] + in_text(e_l)",
            "h = gelu_tanh(norm_0(h))",
            *[f"h = gelu_tanh(norm_{i}(dense_{i}(h)))" for i in range(1, depth - 1)],
            "o = out(h)",
            "mean = o[..., 0:3]",
            "sigma = softplus(o[..., 3]) + sigma_min",
        ],
        "first_layer": "one Linear over concat([e_v, e_l]) split in two: weight = "
        "cat([in_image.weight, in_text.weight], dim=1), bias = in_image.bias",
        "output": {
            "mean": "[B, T, 3] head position of the person doing the task, metres, in the "
            "image's egocentric frame: origin at the camera, x forward (viewing direction on "
            "the ground plane), y left, z up (gravity)",
            "sigma": "[B, T] standard deviation of the isotropic ground-plane Gaussian of "
            "where to stand, metres: softplus(raw) + sigma_min",
        },
        "source": source,
    }
    if model_lib.config_heading(config):
        _add_heading(spec, width, modes)
    if modes == 1:
        return spec
    # A mixture head: K regions and their weights.
    spec["forward"] = [
        *spec["forward"][:-3],
        f"o = out(h).reshape(..., {modes}, 5)",
        "weight = softmax(o[..., 0], dim=-1)",
        "mean = o[..., 1:4]",
        "sigma = softplus(o[..., 4]) + sigma_min",
    ]
    spec["output"] = {
        "weight": f"[B, T, {modes}] the weight of each mode (softmax of the logits, sums to 1)",
        "mean": f"[B, T, {modes}, 3] each mode's head position, metres, in the image's "
        "egocentric frame: origin at the camera, x forward (viewing direction on the ground "
        "plane), y left, z up (gravity)",
        "sigma": f"[B, T, {modes}] each mode's standard deviation of the isotropic "
        "ground-plane Gaussian of where to stand, metres: softplus(raw) + sigma_min",
        "single_region": "mean = sum_k weight_k mean_k; sigma^2 = sum_k weight_k (sigma_k^2 "
        "+ |mean_k,xy - mean_xy|^2 / 2): the mixture's moment-matched isotropic region",
    }
    spec.update(modes=modes, mode_layout=tp.MODE_LAYOUT)
    return spec


def _add_heading(spec: dict, width: int, modes: int) -> None:
    """head.json's heading: the Linear `heading` beside `out`, its layout and output."""
    spec["layers"].append(
        dict(name="heading", type="linear", in_features=width, out_features=3 * modes, bias=True)
    )
    per = "" if modes == 1 else f", {modes}"
    spec["heading"] = {
        "layout": tp.HEADING_LAYOUT,
        "eps": model_lib.HEADING_EPS,
        "forward": [
            f"r = heading(h).reshape(..., {modes}, 3)",
            "mean = atan2(r[..., 1], r[..., 0])",
            "kappa = softplus(r[..., 2])",
        ],
        "output": f"[B, T{per}] mean: the yaw to face, radians in (-pi, pi], in the image's "
        "egocentric frame (0 = x forward, pi / 2 = y left); kappa >= 0: the concentration "
        "of a von Mises distribution over that yaw",
    }


def preprocess_spec(clip_config) -> dict:
    return {
        "format": "slapjax-preprocess",
        "image_size": int(clip_config.vision.image_size),
        "channels": "RGB",
        "resize": tp.RESIZE_MODE,
        "resize_note": "shorter side to image_size with PIL bicubic, long side "
        "int(image_size * long / short), then a centre crop at ((h - S) // 2, (w - S) // 2); "
        "an image already image_size square is used as is. The training frames were cut this "
        "way by `python -m data_pipeline prepare` and stored square at image_size.",
        "rescale": 1.0 / 255.0,
        "mean": [float(v) for v in clip_lib.CLIP_MEAN],
        "std": [float(v) for v in clip_lib.CLIP_STD],
        "pixel_values": "float32 [B, 3, S, S] = (uint8 / 255 - mean) / std",
        "text": {
            "tokenizer": "slapjax.clip.tokenizer, as in training (clip/tokenizer.json holds "
            "the same BPE for transformers clients, which differ on special-token text)",
            "clean": "ftfy.fix_text, html.unescape twice, collapse whitespace, lower case",
            "context_length": int(clip_config.text.max_position_embeddings),
            "ids": "<|startoftext|> text <|endoftext|>, truncated to context_length, "
            "zero padded; pooled at the first <|endoftext|>",
        },
        "embeddings": {
            "l2_normalize": True,
            "eps": model_lib.EMBEDDING_EPS,
            "formula": "e / (||e||_2 + eps), for get_image_features and get_text_features",
        },
    }


def write_tokenizer(clip_dir: Path, context_length: int) -> None:
    """The trainer's BPE tables as a transformers CLIPTokenizer (tokenizer.json)."""
    import transformers

    bpe = clip_tokenizer.default_tokenizer()  # its tables do not depend on the length
    hf = transformers.CLIPTokenizer(
        vocab=dict(bpe.encoder),
        merges=[tuple(m) for m in bpe.merges],
        model_max_length=context_length,
    )
    hf.save_pretrained(str(clip_dir))


README_TEXT = """\
# SLAP export ({dim}-d CLIP embeddings, {size} px images)

From `{workdir}` at step {step}. Load it with PyTorch alone:

```python
from slapjax.export.torch_predictor import SlapPredictor  # or vendor it with clip/tokenizer.py
predictor = SlapPredictor.from_export("{name}")
mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
```

- `clip/`: a `transformers.CLIPModel` folder (config.json, model.safetensors) holding the
  trained vision tower E_V and the frozen text tower E_L, and its `CLIPTokenizer` for other
  clients (the predictor tokenizes exactly as training did, with slapjax's tokenizer).
- `head.safetensors`, `head.json`: the head A_theta ({depth} layers, width {width}, GELU
  (tanh approximation), LayerNorm eps {eps}); `head.json` lists its layers and forward pass.
- `preprocess.json`: images RGB, shorter side to {size} (PIL bicubic), centre crop, /255,
  CLIP mean/std; both embeddings L2-normalised before the head.
- `manifest.json`: size and sha256 of every file the predictor reads.

Outputs, per (image, task): `mean` [3], the head position of the person doing the task in
the image's egocentric frame (origin at the camera, x forward, y left, z up; metres), and
`sigma`, the ground-plane standard deviation of where they stand (metres,
softplus(raw) + {sigma_min}).
"""

README_MODES = """
A mixture head: {modes} weighted regions per (image, task), `head.json` `"modes": {modes}`.
`predictor.predict_modes(images, tasks)` gives weight [B, T, {modes}], mean [B, T, {modes}, 3]
and sigma [B, T, {modes}] in the head's order; `predictor.predict_mixture(images, tasks)` the
list `[(weight, mean, sigma), ...]` per image and task, heaviest first; `predictor.predict`
the mixture's moment-matched single region.
"""


README_HEADING = """
With a heading (head.json `"heading"`): `predictor.predict_heading(images, tasks)` gives the
yaw to face in each region, mean [B, T] (radians, the image's egocentric frame: 0 forward,
pi / 2 left) and kappa [B, T], the concentration of a von Mises over it ([B, T, K] per mode
for a mixture head).
"""


README_ONNX = """
## ONNX

`onnx/image.onnx` (pixel_values [B, 3, S, S], task_embeddings [B, T, D] -> image_embeddings,
then each task's region) and `onnx/text.onnx` (input_ids [N, context] -> text_embeddings),
made by PyTorch's ONNX exporter from the modules above; `onnx/onnx.json` describes them.
Read them with onnxruntime alone:

```python
from slapjax.export.onnx_predictor import OnnxPredictor  # numpy + onnxruntime, no torch
predictor = OnnxPredictor.from_export(".")
mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
```
"""

README_ONNX_ONLY = """
Load it with onnxruntime alone (numpy and the trainer's tokenizer; no torch, no JAX):

```python
from slapjax.export.onnx_predictor import OnnxPredictor  # or vendor it with export_folder.py
predictor = OnnxPredictor.from_export(".")
mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
```

- `onnx/image.onnx`: pixel_values [B, 3, S, S] (preprocess.json) and task_embeddings
  [B, T, D] (text.onnx's, one row of tasks per image) -> image_embeddings [B, D], then each
  task's region: mean [B, T, 3] and sigma [B, T] (a mixture head: weight, mean and sigma
  with a mode axis K). The trained vision tower E_V and the head A_theta.
- `onnx/text.onnx`: input_ids [N, context] int64 (CLIP BPE as preprocess.json says) ->
  text_embeddings [N, D]. The frozen text tower E_L.
- `onnx/onnx.json`: the graphs' inputs, outputs, exporter and opset.
- `head.json`, `preprocess.json`: the head's description and the preprocessing.
- `manifest.json`: size and sha256 of every file the predictor reads.

Outputs, per (image, task): `mean` [3], the head position of the person doing the task in
the image's egocentric frame (origin at the camera, x forward, y left, z up; metres), and
`sigma`, the ground-plane standard deviation of where they stand (metres).
"""


def write_manifest(folder: Path, formats: tuple[str, ...] = ("torch",)) -> dict:
    """manifest.json: size and sha256 of every file the `formats`' backends read.

    A torch-only folder's manifest has no "formats" (as before ONNX); others list them.
    """
    names = dict.fromkeys(name for f in formats for name in export_folder.BACKEND_FILES[f])
    files = {}
    for name in names:
        path = folder / name
        files[name] = {"size": path.stat().st_size, "sha256": tp.sha256_file(path)}
    manifest = {"format": tp.FORMAT, "format_version": tp.FORMAT_VERSION}
    if tuple(formats) != ("torch",):
        manifest["formats"] = list(formats)
    manifest["files"] = files
    (folder / tp.MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


# =============================================================================
# Checking the folder against JAX
# =============================================================================


def jax_predictions(
    params, clip_config, head, images_uint8, tasks, modes: int = 1
) -> dict[str, np.ndarray]:
    """The JAX model's embeddings and regions for every image x every task (float32).

    The same functions the trainer uses, in one jitted call: one compile, not one per op.
    With `modes` > 1 the regions are every mode's: weight, mean and sigma (head order). A
    head with a heading adds heading_mean and heading_kappa ([B, T] or [B, T, K]).
    """
    clip_config = clip_config.replace(dtype="float32")
    ids = clip_lib.tokenize(list(tasks), clip_config.text.max_position_embeddings)

    @jax.jit
    def run(params, images, ids):
        e_v = model_lib.image_embeddings(params["clip"], clip_config, images)
        e_l = model_lib.text_embeddings(params["clip"], clip_config, ids)
        grid = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
        extra = {}
        if head.heading:
            out, heading = head.apply({"params": params["head"]}, e_v, grid, with_heading=True)
            extra["heading_mean"], extra["heading_kappa"] = model_lib.heading_angles(heading)
        else:
            out = head.apply({"params": params["head"]}, e_v, grid)
        if modes == 1:
            mu, sigma = out
            return dict(e_v=e_v, e_l=e_l, mean=mu, sigma=sigma, **extra)
        weight, mu, sigma = model_lib.mixture_outputs(out, modes)
        return dict(e_v=e_v, e_l=e_l, weight=weight, mean=mu, sigma=sigma, **extra)

    out = run(params, jnp.asarray(images_uint8), jnp.asarray(ids))
    return {k: np.asarray(v) for k, v in out.items()}


def verify(
    folder: Path,
    params,
    clip_config,
    head,
    atol: float = 1e-4,
    modes: int = 1,
    backend: str = "torch",
    reference: dict | None = None,
) -> dict[str, float]:
    """Max |predictor - JAX| on random images and VERIFY_TASKS; ExportError beyond `atol`.

    `backend`: "torch" (`SlapPredictor`) or "onnx" (`OnnxPredictor`, onnxruntime). A mixture
    head (`modes` > 1) is compared mode by mode: weight, mean and sigma. `reference`: the JAX
    answers (`jax_predictions` on `check_images`), when already computed.
    """
    images = check_images(clip_config)
    ref = reference or jax_predictions(params, clip_config, head, images, VERIFY_TASKS, modes)
    if backend == "torch":
        predictor = tp.SlapPredictor.from_export(folder)
        name = "the torch predictor"
    else:
        from slapjax.export import onnx_predictor

        predictor = onnx_predictor.OnnxPredictor.from_export(folder)
        name = "the onnxruntime predictor"
    if predictor.modes != modes:
        raise ExportError(f"{folder / tp.HEAD_JSON}: reads as {predictor.modes} modes, not {modes}")
    got = {
        "e_v": predictor.image_embeddings(images),
        "e_l": predictor.text_embeddings(list(VERIFY_TASKS)),
    }
    if modes == 1:
        got["mean"], got["sigma"] = predictor.predict(images, list(VERIFY_TASKS))
    else:
        got["weight"], got["mean"], got["sigma"] = predictor.predict_modes(
            images, list(VERIFY_TASKS)
        )
    if "heading_mean" in ref:
        if not getattr(predictor, "heading", False):
            raise ExportError(f"{folder / tp.HEAD_JSON}: {name} reads no heading")
        got["heading_mean"], got["heading_kappa"] = predictor.predict_heading(
            images, list(VERIFY_TASKS)
        )
    diffs = {k: float(np.abs(_numpy(got[k]) - ref[k]).max()) for k in ref}
    if "heading_mean" in ref:
        # Angles compared on the circle (a mean near +-pi may land on either side), kappa
        # relative to its size where it is large (a von Mises' kappa of 50 is 50 +- 5e-5).
        turn = _numpy(got["heading_mean"]) - ref["heading_mean"]
        diffs["heading_mean"] = float(np.abs(np.angle(np.exp(1j * turn))).max())
        kappa = ref["heading_kappa"]
        diffs["heading_kappa"] = float(
            (np.abs(_numpy(got["heading_kappa"]) - kappa) / np.maximum(np.abs(kappa), 1.0)).max()
        )
    bad = {k: v for k, v in diffs.items() if not v <= atol}
    if bad:
        raise ExportError(
            f"{name} disagrees with JAX beyond {atol}: "
            + ", ".join(f"{k} max |diff| {v:.3g}" for k, v in bad.items())
        )
    return diffs


def check_images(clip_config) -> np.ndarray:
    """The export's check images: 3 random uint8 images at the tower's size (seed 0)."""
    size = clip_config.vision.image_size
    return np.random.default_rng(0).integers(0, 256, (3, size, size, 3), dtype=np.uint8)


def _numpy(value) -> np.ndarray:
    return value.cpu().numpy() if hasattr(value, "cpu") else np.asarray(value)


# =============================================================================
# The export
# =============================================================================


def _check_target(out: Path) -> None:
    # Only an earlier export (or an empty folder) may be replaced: never a user's folder.
    if out.exists() and not (
        out.is_dir() and (not any(out.iterdir()) or (out / tp.MANIFEST).is_file())
    ):
        raise ExportError(f"{out}: exists and is not an export folder; refusing to replace it")


def export_run(
    workdir,
    out,
    step: int | None = None,
    *,
    check: bool = True,
    atol: float = 1e-4,
    format: str = "torch",
) -> dict:
    """Writes the export of `workdir` (latest step by default) to `out`; returns a summary.

    `format`: "torch", "onnx" or "both" (`FORMATS`; see the module docstring).
    """
    if format not in FORMATS:
        raise ExportError(f"format {format!r}: choose one of {', '.join(FORMATS)}")
    workdir, out = Path(workdir).absolute(), Path(out).absolute()
    if not (workdir / checkpoints.CONFIG).is_file():
        raise ExportError(f"{workdir}: not a training run (no {checkpoints.CONFIG})")
    steps = checkpoints.checkpoint_steps(workdir)
    if not steps:
        raise ExportError(f"{workdir / checkpoints.CHECKPOINTS}: holds no checkpoint")
    if step is not None and step not in steps:
        have = ", ".join(map(str, steps))
        raise ExportError(f"{workdir / checkpoints.CHECKPOINTS}: no step {step} (have {have})")
    _check_target(out)
    try:
        # Verified against each step's checksums; a damaged newest step is named on stderr
        # and the newest intact one exported instead (an explicit `step` is never replaced).
        run = Run.from_workdir(str(workdir), step)
    except RunError as e:
        raise ExportError(str(e)) from None
    return write_export(run, out, check=check, atol=atol, workdir=workdir, format=format)


def write_export(
    run: Run,
    out,
    *,
    check: bool = True,
    atol: float = 1e-4,
    workdir=None,
    format: str = "torch",
) -> dict:
    """Writes the export of a loaded `Run` to `out` (atomically, checked); returns a summary.

    `export_run` for a run folder; a Run built from parameters in memory (no folder, step
    None) is written the same way. `workdir`: the run folder head.json and README.md name
    (default `run.workdir`, None for a Run from memory). `format`: "torch", "onnx" or "both".
    """
    if format not in FORMATS:
        raise ExportError(f"format {format!r}: choose one of {', '.join(FORMATS)}")
    formats = FORMATS[format]
    out = Path(out).absolute()
    _check_target(out)
    config, clip_config, params = run.config, run.clip_config, run.params
    head, step = run.head, run.step
    workdir = run.workdir if workdir is None else workdir
    source = {
        "workdir": str(workdir),
        "step": None if step is None else int(step),
        "clip_preset": str(config.clip.get("preset", "")),
        "trained_compute_dtype": str(run.clip_config.dtype),
    }
    modes = run.modes
    if run.heading and "onnx" in formats:
        raise ExportError(
            f"format {format!r}: the ONNX graphs carry no heading yet and this run has one "
            "(model.heading); export it with --format torch"
        )

    from safetensors.numpy import save_file

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        clip_lib.save_hf(clip_config, params["clip"], tmp / tp.CLIP_DIR)
        pre = preprocess_spec(clip_config)
        write_tokenizer(tmp / tp.CLIP_DIR, pre["text"]["context_length"])
        spec = head_spec(config, clip_config, source)
        save_file(
            head_tensors(params["head"], spec["depth"]),
            str(tmp / tp.HEAD_WEIGHTS),
            metadata={"format": "pt"},
        )
        (tmp / tp.HEAD_JSON).write_text(json.dumps(spec, indent=2) + "\n")
        (tmp / tp.PREPROCESS_JSON).write_text(json.dumps(pre, indent=2) + "\n")
        readme = README_TEXT + (README_MODES.format(modes=modes) if modes > 1 else "")
        readme += README_HEADING if run.heading else ""
        (tmp / tp.README).write_text(
            readme.format(
                dim=spec["embedding_dim"],
                size=pre["image_size"],
                workdir=workdir,
                step=step,
                name=out.name,
                depth=spec["depth"],
                width=spec["width"],
                eps=spec["layer_norm_eps"],
                sigma_min=spec["sigma_min"],
            )
        )
        write_manifest(tmp)
        diffs = onnx_diffs = onnx_spec = reference = None
        if check:
            images = check_images(clip_config)
            reference = jax_predictions(params, clip_config, head, images, VERIFY_TASKS, modes)
            diffs = verify(tmp, params, clip_config, head, atol, modes, reference=reference)
        if "onnx" in formats:
            onnx_spec = _write_onnx(tmp, formats)
            if check:
                onnx_diffs = verify(
                    tmp, params, clip_config, head, atol, modes, "onnx", reference=reference
                )
        files_lib.open_permissions(tmp)
        _replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    files = {
        str(p.relative_to(out)): p.stat().st_size for p in sorted(out.rglob("*")) if p.is_file()
    }
    step = None if step is None else int(step)
    summary = {"folder": str(out), "step": step, "files": files, "max_abs_diff": diffs}
    if "onnx" in formats:
        summary.update(
            formats=list(formats),
            onnx_max_abs_diff=onnx_diffs,
            onnx_exporter={k: onnx_spec[k]["exporter"] for k in ("image", "text")},
        )
    return summary


def _write_onnx(tmp: Path, formats: tuple[str, ...]) -> dict:
    """The ONNX graphs from the torch predictor of the folder `tmp`, then its manifest again
    (without the torch files when `formats` has no torch). Returns onnx.json's content."""
    from slapjax.export import export_onnx

    predictor = tp.SlapPredictor.from_export(tmp, verify_checksums=False)
    spec = export_onnx.export_graphs(predictor, tmp / export_folder.ONNX_DIR)
    del predictor
    if "torch" not in formats:  # nothing stored twice: the graphs hold every weight
        shutil.rmtree(tmp / tp.CLIP_DIR)
        (tmp / tp.HEAD_WEIGHTS).unlink()
        # The title and "From <workdir> at step N.", then the ONNX folder's own text.
        readme = tmp / tp.README
        title, blank, source = readme.read_text().split("\n")[:3]
        source = source.split(" Load it with PyTorch")[0]
        readme.write_text("\n".join([title, blank, source]) + "\n" + README_ONNX_ONLY)
    else:
        (tmp / tp.README).write_text((tmp / tp.README).read_text() + README_ONNX)
    write_manifest(tmp, formats)
    return spec


def _replace(tmp: Path, out: Path) -> None:
    """Renames `tmp` to `out`; an earlier export is moved aside first and deleted after."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    os.replace(out, old / out.name)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)
