"""The ONNX graphs of an export, made by PyTorch's ONNX exporter from the torch predictor.

    graphs = export_graphs(SlapPredictor.from_export(folder), folder / "onnx")

Two graphs, each a plain ONNX file (weights inside, no external data), with dynamic batch
and task axes:

    onnx/image.onnx   pixel_values [B, 3, S, S] float32 (preprocess.json's pixels),
                      task_embeddings [B, T, D] float32 (text.onnx's, one row per image)
                      -> image_embeddings [B, D] (E_V, L2-normalised), then every task's
                      region: mean [B, T, 3], sigma [B, T]; a mixture head (K > 1) gives
                      weight [B, T, K], mean [B, T, K, 3], sigma [B, T, K] (its modes)
    onnx/text.onnx    input_ids [N, context] int64 (the trainer's tokenizer, zero padded)
                      -> text_embeddings [N, D] (E_L, L2-normalised)

The vision tower and the head live in image.onnx, the text tower in text.onnx: each weight is
stored once. `onnx/onnx.json` names the inputs and outputs, the exporter and the opset.

The graphs come from the torch predictor's own modules (transformers' CLIPModel and
`torch_predictor.AffordanceHead`), so the ONNX answers are the torch answers by construction,
and `writer.verify` holds both to JAX's. The exporter is `torch.onnx.export(dynamo=True)`
(torch.export, the path PyTorch now maintains); should it fail on a model, the TorchScript
exporter (`dynamo=False`) is tried and onnx.json says which one wrote the graphs, and why.
Each graph is checked with `onnx.checker.check_model(full_check=True)`.

Needs torch, transformers, onnx and onnxscript (the dynamo exporter's); no JAX.
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from pathlib import Path

import torch

from slapjax.export import export_folder as ef
from slapjax.export.export_folder import IMAGE_INPUTS, TEXT_INPUTS, TEXT_OUTPUTS, image_outputs


class ImageGraph(torch.nn.Module):
    """E_V, normalised, and the head on every (image, task) pair: image.onnx's forward."""

    def __init__(self, clip_model, head, eps: float):
        super().__init__()
        self.clip, self.head, self.eps = clip_model, head, eps

    def forward(self, pixel_values, task_embeddings):
        features = _features(self.clip.get_image_features(pixel_values=pixel_values))
        e_v = features / (torch.linalg.vector_norm(features, dim=-1, keepdim=True) + self.eps)
        return (e_v, *self.head(e_v, task_embeddings))


class TextGraph(torch.nn.Module):
    """E_L, normalised: text.onnx's forward."""

    def __init__(self, clip_model, eps: float):
        super().__init__()
        self.clip, self.eps = clip_model, eps

    def forward(self, input_ids):
        features = _features(self.clip.get_text_features(input_ids=input_ids))
        return features / (torch.linalg.vector_norm(features, dim=-1, keepdim=True) + self.eps)


def _features(out) -> torch.Tensor:
    # transformers 5 returns a model output whose pooler_output is the projection.
    return out if isinstance(out, torch.Tensor) else out.pooler_output


@contextlib.contextmanager
def _quiet():
    """The exporter's chatter (torchvision ops it skips, deprecation notes) off the console."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo")]
    levels = [logger.level for logger in loggers]
    try:
        for logger in loggers:
            logger.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def _export(module, args, path: Path, inputs, outputs, dims: dict) -> dict:
    """`module` to `path` with the dynamo exporter, else TorchScript's; what was used."""
    import onnx

    # One Dim per label: the batch axis of both image inputs is the same one.
    labels = {label for axes in dims.values() for label in axes.values()}
    dim = {label: torch.export.Dim(label) for label in sorted(labels)}
    dynamic_shapes = {
        name: {axis: dim[label] for axis, label in axes.items()} for name, axes in dims.items()
    }
    try:
        with _quiet():
            program = torch.onnx.export(
                module, args, dynamo=True, input_names=list(inputs), output_names=list(outputs),
                dynamic_shapes=dynamic_shapes, verbose=False, external_data=False,
            )  # fmt: skip
            program.save(str(path), external_data=False)
        used = {"exporter": "torch.onnx.export(dynamo=True)"}
    except Exception as e:  # the dynamo exporter could not take this model: TorchScript's
        axes = {name: dict(axes) for name, axes in dims.items()}
        with _quiet():
            torch.onnx.export(
                module, args, str(path), dynamo=False, input_names=list(inputs),
                output_names=list(outputs), dynamic_axes=axes, opset_version=17,
            )  # fmt: skip
        used = {
            "exporter": "torch.onnx.export(dynamo=False) (TorchScript)",
            "why_not_dynamo": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}",
        }
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    used["opset"] = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    return used


def export_graphs(predictor, out: Path) -> dict:
    """Writes image.onnx, text.onnx and onnx.json under `out` from a torch `SlapPredictor`.

    Returns onnx.json's content. Any failure (the exporter, onnx.checker) raises.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clip_model, head = predictor.clip.cpu().eval(), predictor.head.cpu().eval()
    size, dim, eps = predictor.image_size, head.in_image.in_features, predictor.norm_eps
    modes = head.modes
    # Example inputs of sizes > 1 on every dynamic axis (torch.export specialises 0 and 1).
    pixels = torch.zeros(2, 3, size, size)
    tasks = torch.zeros(2, 3, dim)
    ids = predictor.token_ids(["turn on the stove", "wash the dishes"])
    outputs = image_outputs(modes)
    image = _export(
        ImageGraph(clip_model, head, eps).eval(), (pixels, tasks), out / "image.onnx",
        IMAGE_INPUTS, outputs,
        {"pixel_values": {0: "batch"}, "task_embeddings": {0: "batch", 1: "tasks"}},
    )  # fmt: skip
    text = _export(
        TextGraph(clip_model, eps).eval(), (ids,), out / "text.onnx",
        TEXT_INPUTS, TEXT_OUTPUTS, {"input_ids": {0: "texts"}},
    )  # fmt: skip
    spec = {
        "format": "slapjax-onnx",
        "modes": modes,
        "image_size": size,
        "embedding_dim": dim,
        "context_length": predictor.context_length,
        "image": {
            "file": Path(ef.ONNX_IMAGE).name,
            "inputs": {
                "pixel_values": f"float32 [batch, 3, {size}, {size}]: preprocess.json's "
                "pixel_values (uint8 / 255 - mean) / std, RGB, centre-cropped",
                "task_embeddings": f"float32 [batch, tasks, {dim}]: text.onnx's "
                "text_embeddings, the tasks asked of each image (one row per image)",
            },
            "outputs": list(outputs),
            **image,
        },
        "text": {
            "file": Path(ef.ONNX_TEXT).name,
            "inputs": {
                "input_ids": f"int64 [texts, {predictor.context_length}]: preprocess.json's "
                "text ids (the trainer's CLIP BPE, start and end tokens, zero padded)"
            },
            "outputs": list(TEXT_OUTPUTS),
            **text,
        },
        "outputs": {
            "image_embeddings": f"[batch, {dim}] E_V(image) / (|E_V(image)| + eps)",
            "text_embeddings": f"[texts, {dim}] E_L(ids) / (|E_L(ids)| + eps)",
            **{f"{k}": v for k, v in _region_outputs(modes).items()},
        },
        "torch": torch.__version__,
    }
    (out / Path(ef.ONNX_JSON).name).write_text(json.dumps(spec, indent=2) + "\n")
    return spec


def _region_outputs(modes: int) -> dict[str, str]:
    frame = "metres, the image's egocentric frame (x forward, y left, z up)"
    if modes == 1:
        return {
            "mean": f"[batch, tasks, 3] where the person's head is, {frame}",
            "sigma": "[batch, tasks] ground-plane standard deviation of where to stand, metres",
        }
    return {
        "weight": f"[batch, tasks, {modes}] each mode's weight (softmax; sums to 1)",
        "mean": f"[batch, tasks, {modes}, 3] each mode's head position, {frame}",
        "sigma": f"[batch, tasks, {modes}] each mode's ground-plane standard deviation, metres",
    }
