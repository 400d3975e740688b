"""SLAP on ONNX Runtime: an export's ONNX graphs, read with onnxruntime and numpy alone.

    predictor = OnnxPredictor.from_export("runs/synthetic/export")      # --format onnx|both
    mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
    weight, mean, sigma = predictor.predict_modes(images, tasks)    # every mode, head order
    modes = predictor.predict_mixture(images, tasks)  # [b][t] = [(weight, mean, sigma), ...]

The interface and the answers of `torch_predictor.SlapPredictor` (within float32 rounding:
two programs of the same float32 model), with numpy arrays where it returns tensors:
`predict`, `predict_modes`, `predict_mixture`, `predict_fused`, `predict_each` (the
service's batched entry point), `image_embeddings`, `text_embeddings`, `token_ids`,
`pixels`, `modes`, `image_size`. The same inputs are refused with the same messages: both
read the folder and the inputs through `slapjax.export.export_folder` (an empty task is a
ValueError naming its position, a bad image array a ValueError, a region that is not finite
a `NonFiniteError` naming the image and the task).

Needs onnxruntime, numpy, PIL and the trainer's tokenizer (`slapjax.clip.tokenizer`, plain
Python reading CLIP's BPE file from the open-clip-torch wheel): no torch, no transformers, no
JAX (tests/test_layers.py holds it to that). A robot vendors this file with export_folder.py,
slapjax/clip/tokenizer.py and the package files above them, as it would the torch predictor.

The graphs (`slapjax.export.export_onnx`): onnx/text.onnx takes token ids and gives E_L's
normalised embeddings; onnx/image.onnx takes the CLIP-normalised pixels and each image's task
embeddings and gives E_V's normalised embedding and every task's region (a mixture head: its
modes), so one image and its tasks cost one run of image.onnx once the task embeddings are
cached. Loading checks the manifest (sizes, sha256 of every file read), head.json,
preprocess.json and onnx.json, and the graphs' inputs and outputs against them.

`device`: "cpu" (onnxruntime's CPU provider), or "cuda" / "cuda:N" where the installed
onnxruntime has the CUDA provider (onnxruntime-gpu); `threads`: intra-op threads (0: all
cores). For TensorRT, feed onnx/image.onnx and onnx/text.onnx to trtexec or to
onnxruntime's TensorRT provider (README, "On a robot").
"""

from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from slapjax.clip import tokenizer as clip_tokenizer
from slapjax.export import export_folder as ef
from slapjax.export.export_folder import ExportError, NonFiniteError  # noqa: F401


def providers_for(device: str) -> list:
    """onnxruntime execution providers for `device`; ValueError in one line when missing."""
    device = str(device)
    available = ort.get_available_providers()
    if device == "cpu":
        return ["CPUExecutionProvider"]
    kind, _, index = device.partition(":")
    if kind == "cuda" and (not index or index.isdigit()):
        if "CUDAExecutionProvider" not in available:
            raise ValueError(
                f"device {device!r}: this onnxruntime {ort.__version__} has no CUDA provider "
                f"(has {', '.join(available)}); install onnxruntime-gpu or use --device cpu"
            )
        return [("CUDAExecutionProvider", {"device_id": int(index or 0)}), "CPUExecutionProvider"]
    raise ValueError(f"device {device!r}: the onnxruntime backend runs on cpu or cuda[:N]")


def _session(path: Path, providers: list, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # errors only
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers)
    except Exception as e:  # onnxruntime's own error types (InvalidProtobuf, Fail, ...)
        message = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ExportError(f"{path}: onnxruntime cannot load this graph ({message})") from None


def _check_io(session, path: Path, inputs: dict, outputs: Sequence[str]) -> None:
    """The graph's inputs (name -> expected static dims, None for a dynamic one) and outputs."""
    got = {i.name: i.shape for i in session.get_inputs()}
    if list(got) != list(inputs):
        raise ExportError(f"{path}: inputs {list(got)}, this predictor feeds {list(inputs)}")
    for name, dims in inputs.items():
        shape = got[name]
        fixed = [d if isinstance(d, int) else None for d in shape]
        if len(shape) != len(dims) or any(
            e is not None and f != e for f, e in zip(fixed, dims, strict=True)
        ):
            raise ExportError(f"{path}: input {name!r} has shape {shape}, expected {dims}")
    names = [o.name for o in session.get_outputs()]
    if names != list(outputs):
        raise ExportError(f"{path}: outputs {names}, head.json implies {list(outputs)}")


class OnnxPredictor:
    """An export's ONNX graphs in onnxruntime: `predict(images, tasks) -> (mean, sigma)`."""

    def __init__(
        self,
        image_session,
        text_session,
        tokenizer,
        modes: int,
        preprocess: dict,
        device: str = "cpu",
        text_cache: MutableMapping[str, np.ndarray] | None = None,
    ):
        self.image_session = image_session
        self.text_session = text_session
        self.tokenizer = tokenizer
        self.preprocess = preprocess
        self.device = device
        self._modes = int(modes)
        self.image_size = int(preprocess["image_size"])
        self.context_length = int(preprocess["text"]["context_length"])
        self.norm_eps = float(preprocess["embeddings"]["eps"])
        self.embedding_dim = int(image_session.get_inputs()[1].shape[-1])
        self._mean = np.asarray(preprocess["mean"], np.float32).reshape(1, 3, 1, 1)
        self._std = np.asarray(preprocess["std"], np.float32).reshape(1, 3, 1, 1)
        self._outputs = list(ef.image_outputs(self._modes))
        # Task string -> normalised embedding: a dict kept for life, or the caller's mapping.
        self._text: MutableMapping[str, np.ndarray] = {} if text_cache is None else text_cache

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_export(
        cls,
        folder,
        device: str = "cpu",
        verify_checksums: bool = True,
        text_cache: MutableMapping[str, np.ndarray] | None = None,
        threads: int = 0,
    ) -> OnnxPredictor:
        """Loads an export's ONNX graphs; ExportError names any missing, bad or corrupted file
        (and says which backend reads a folder exported without ONNX).

        ValueError when onnxruntime cannot run on `device` here.
        """
        providers = providers_for(device)
        folder = Path(folder)
        ef.check_export(folder, verify_checksums=verify_checksums, backend="onnx")
        head_json = folder / ef.HEAD_JSON
        head = ef.read_json(folder, ef.HEAD_JSON)
        modes = ef.head_modes(head, head_json)
        dim = ef.field(head, "embedding_dim", int, head_json)
        pre = ef.read_json(folder, ef.PREPROCESS_JSON)
        ef.check_preprocess(pre, folder / ef.PREPROCESS_JSON)
        spec = ef.read_json(folder, ef.ONNX_JSON)
        source = folder / ef.ONNX_JSON
        if ef.field(spec, "format", str, source) != "slapjax-onnx":
            raise ExportError(
                f"{source}: not a slapjax ONNX description (format {spec['format']!r})"
            )
        if ef.field(spec, "modes", int, source) != modes:
            raise ExportError(f"{source}: modes {spec['modes']}, {head_json} says {modes}")
        size, context = pre["image_size"], pre["text"]["context_length"]
        image = _session(folder / ef.ONNX_IMAGE, providers, threads)
        _check_io(image, folder / ef.ONNX_IMAGE,
                  {"pixel_values": [None, 3, size, size], "task_embeddings": [None, None, dim]},
                  ef.image_outputs(modes))  # fmt: skip
        text = _session(folder / ef.ONNX_TEXT, providers, threads)
        _check_io(text, folder / ef.ONNX_TEXT, {"input_ids": [None, context]}, ef.TEXT_OUTPUTS)
        # The trainer's tokenizer, as the torch predictor uses (FileNotFoundError when the
        # open-clip-torch wheel with the BPE file is not installed).
        tokenizer = clip_tokenizer.default_tokenizer()
        return cls(image, text, tokenizer, modes, pre, str(device), text_cache=text_cache)

    # ------------------------------------------------------------------ towers

    @property
    def modes(self) -> int:
        """K, the regions the head gives per (image, task): head.json's "modes", else 1."""
        return self._modes

    def pixels(self, images) -> np.ndarray:
        """Images (see `export_folder.read_images`) -> CLIP-normalised float32 [B, 3, S, S]."""
        arrays = [ef.square_crop(a, self.image_size) for a in ef.as_arrays(images)]
        x = np.stack(arrays).transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
        return np.ascontiguousarray((x - self._mean) / self._std)

    def _image_graph(self, pixels: np.ndarray, e_l: np.ndarray) -> list[np.ndarray]:
        feeds = {"pixel_values": pixels, "task_embeddings": np.ascontiguousarray(e_l, np.float32)}
        return self.image_session.run(self._outputs, feeds)

    def image_embeddings(self, images, batch_size: int = 64) -> np.ndarray:
        """Normalised E_V embeddings [B, D] (float32)."""
        pixels = self.pixels(images)
        out = []
        for i in range(0, len(pixels), batch_size):
            chunk = pixels[i : i + batch_size]
            blank = np.zeros((len(chunk), 1, self.embedding_dim), np.float32)
            out.append(self._image_graph(chunk, blank)[0])
        return np.concatenate(out)

    def token_ids(self, texts: Sequence[str]) -> np.ndarray:
        """Token ids [N, context] int64, made by the trainer's tokenizer itself (zero padded)."""
        return self.tokenizer([str(t) for t in texts], self.context_length).astype(np.int64)

    def text_embeddings(self, texts: Sequence[str], batch_size: int = 256) -> np.ndarray:
        """Normalised E_L embeddings [N, D]; each distinct string runs the graph once.

        ValueError naming `texts[i]` when one is empty once cleaned (see `check_tasks`).
        """
        texts = ef.check_tasks(texts, "texts")
        found = {t: self._text[t] for t in dict.fromkeys(texts) if t in self._text}
        missing = [t for t in dict.fromkeys(texts) if t not in found]
        for i in range(0, len(missing), batch_size):
            chunk = missing[i : i + batch_size]
            feeds = {"input_ids": self.token_ids(chunk)}
            (emb,) = self.text_session.run(list(ef.TEXT_OUTPUTS), feeds)
            fresh = dict(zip(chunk, emb, strict=True))
            found.update(fresh)
            self._text.update(fresh)
        return np.stack([found[t] for t in texts])

    # ------------------------------------------------------------------ regions

    def _head_grid(self, images, tasks) -> tuple[np.ndarray, ...]:
        """The head on the [B, T] grid of `predict` (its outputs, checked finite)."""
        images = ef.read_images(images)
        grid = ef.task_grid(tasks, len(images))
        pixels = self.pixels([array for array, _ in images])
        flat = [t for row in grid for t in row]
        e_l = self.text_embeddings(flat).reshape(len(grid), len(grid[0]), -1)
        out = tuple(self._image_graph(pixels, e_l)[1:])
        ef.refuse_non_finite(out, grid, [path for _, path in images])
        return out

    def predict(self, images, tasks) -> tuple[np.ndarray, np.ndarray]:
        """mean [B, T, 3] (metres, egocentric: x forward, y left, z up) and sigma [B, T].

        `tasks` and the errors as for `SlapPredictor.predict`; a mixture export (K > 1)
        answers each mixture's moment-matched region.
        """
        out = self._head_grid(images, tasks)
        return out if self.modes == 1 else ef.moment_match(*out)

    def predict_modes(self, images, tasks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every mode, in the head's order: weight [B, T, K], mean [B, T, K, 3], sigma
        [B, T, K]; for K = 1 weight 1 and `predict`'s region."""
        return ef.with_mode_axis(self._head_grid(images, tasks))

    def predict_mixture(self, images, tasks) -> list[list[list[tuple[float, np.ndarray, float]]]]:
        """Per image, per task: `[(weight, mean [3], sigma), ...]`, by decreasing weight."""
        weight, mean, sigma = self.predict_modes(images, tasks)
        return [
            [ef.sorted_modes(w, m, s) for w, m, s in zip(*rows, strict=True)]
            for rows in zip(weight, mean, sigma, strict=True)
        ]

    def predict_fused(self, images, poses, tasks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """N views of one place fused in the poses' frame: weight [T, M], mean [T, M, 3],
        sigma [T, M]; `SlapPredictor.predict_fused`'s rule (`slapjax/fusion.py`)."""
        from slapjax import fusion

        return fusion.fuse(*self.predict_modes(images, tasks), poses)

    def predict_each(self, images, task_lists: Sequence[Sequence[str]]) -> list[tuple]:
        """One run of image.onnx for B images, image b asking its own `task_lists[b]`.

        B pairs (mean [T_b, 3], sigma [T_b]), or for a mixture B triples (weight [T_b, K],
        mean [T_b, K, 3], sigma [T_b, K]): `SlapPredictor.predict_each`'s, in numpy.
        """
        rows = [[row] if isinstance(row, str) else list(row) for row in task_lists]
        if any(not row for row in rows):
            raise ValueError("predict_each needs at least one task string for every image")
        rows = [ef.check_tasks(row, f"task_lists[{b}]") for b, row in enumerate(rows)]
        images = ef.read_images(images)
        if len(rows) != len(images):
            raise ValueError(f"predict_each got {len(images)} images and {len(rows)} task lists")
        width = max(len(row) for row in rows)
        # Short rows padded with their own first task (already embedded), cut off again.
        grid = [row + row[:1] * (width - len(row)) for row in rows]
        e_l = self.text_embeddings([t for row in grid for t in row]).reshape(len(grid), width, -1)
        out = self._image_graph(self.pixels([array for array, _ in images]), e_l)[1:]
        ef.refuse_non_finite(out, rows, [path for _, path in images])
        return [tuple(t[b, : len(row)] for t in out) for b, row in enumerate(rows)]
