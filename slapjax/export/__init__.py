"""Export of a trained run for the PyTorch service, and the torch predictor that reads it.

    python -m slapjax export --exp smoke                 # -> runs/smoke/export/
    python -m slapjax export --workdir RUN --out FOLDER [--step N] [--format torch|onnx|both]
    python -m slapjax predict --export FOLDER --image IMG --task "turn on the stove"
        [--backend torch|onnxruntime]
    python -m slapjax serve --export FOLDER [--port 8080] [--backend torch|onnxruntime]

    from slapjax.export.torch_predictor import SlapPredictor   # torch only, no JAX
    predictor = SlapPredictor.from_export("runs/smoke/export")
    mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
    modes = predictor.predict_mixture(images, tasks)  # [b][t]: [(weight, mean, sigma), ...]

    from slapjax.export.onnx_predictor import OnnxPredictor    # onnxruntime, no torch, no JAX
    predictor = OnnxPredictor.from_export("runs/smoke/export")  # exported --format onnx|both

A run trained with `model.modes` = K > 1 (mixture regions) exports a head with K weighted
regions per (image, task): head.json says `"modes": K` and `"mode_layout"`; `predict` then
answers each mixture's moment-matched region, `predict_modes` every mode (tensors, head
order) and `predict_mixture` the lists of (weight, mean, sigma), heaviest first; the predict
command and the service add `"modes": [{"weight", "mean", "sigma"}, ...]` to each region.
One-mode exports (K = 1, and every export before mixtures, whose head.json has no "modes")
are written and answered exactly as before.

The export folder:

    clip/              transformers CLIPModel folder (config.json, model.safetensors) with the
                       trained vision tower and the frozen text tower, plus the CLIP tokenizer
                       (tokenizer.json, tokenizer_config.json)
    head.safetensors   the affordance head A_theta, torch layout (Linear weight [out, in])
    head.json          its layers, sizes, activation, LayerNorm epsilon, output convention and
                       (mixtures only) its number of modes and their layout
    preprocess.json    image size, mean, std, resize mode, text cleaning, embedding normalisation
    manifest.json      size and sha256 of every file above, checked on load
    README.md          the same, for people
    onnx/              (--format onnx or both) image.onnx, text.onnx and onnx.json: the ONNX
                       graphs of the towers and the head; --format onnx leaves out clip/ and
                       head.safetensors, whose weights the graphs hold

Modules: `writer` (JAX side: writes the folder), `cli` (`python -m slapjax export`),
`export_folder` (the folder's checks and the inputs' rules, numpy and PIL: both predictors
read through it), `torch_predictor` (the PyTorch side, JAX-free; a service can vendor it
together with export_folder.py and `slapjax/clip/tokenizer.py`, the training tokenizer it
imports by name), `export_onnx` (torch -> the ONNX graphs), `onnx_predictor` (onnxruntime
and numpy only: no torch, transformers or JAX),
`predict_cli` (`python -m slapjax predict`), `serve` and `serving/` (the reference HTTP
service, `python -m slapjax.export.serve` or `python -m slapjax serve`). Importing this
package imports neither JAX nor torch; the names below load their module on first use.
"""

from __future__ import annotations

from slapjax import lazy

_LAZY = {
    "SlapPredictor": "slapjax.export.torch_predictor",
    "ExportError": "slapjax.export.torch_predictor",
    "NonFiniteError": "slapjax.export.torch_predictor",
    "export_run": "slapjax.export.writer",
    "OnnxPredictor": "slapjax.export.onnx_predictor",
}

__all__ = sorted(_LAZY)

__getattr__, __dir__ = lazy.attach(__name__, _LAZY)
