"""SLAP on PyTorch: load an export folder and predict task regions, with no JAX anywhere.

    predictor = SlapPredictor.from_export("runs/synthetic/export")        # device="cuda" too
    mean, sigma = predictor.predict(images, ["turn on the stove", "wash the dishes"])
    # mean [B, T, 3]: egocentric frame of each image (x forward, y left, z up), metres
    # sigma [B, T]:   ground-plane standard deviation of the region, metres
    weight, mean, sigma = predictor.predict_modes(images, tasks)    # every mode, head order
    modes = predictor.predict_mixture(images, tasks)  # [b][t] = [(weight, mean, sigma), ...]

Needs torch, transformers, safetensors, numpy and PIL, and for the text the trainer's own
tokenizer: `slapjax.clip.tokenizer` (plain Python on ftfy, regex and numpy, reading CLIP's BPE
file from the installed open-clip-torch wheel), imported by name: `slapjax/clip/__init__.py`
loads its modules lazily, so this imports the tokenizer alone and no JAX. The folder's
checks and the inputs' rules are `slapjax.export.export_folder` (numpy and PIL), which the
ONNX predictor shares; it reads images of any mode and bit depth with `slapjax.images`
(numpy and PIL). Nothing else of slapjax is read, so a service can vendor this file with
export_folder.py and the package files above them (slapjax/__init__.py, slapjax/images.py,
slapjax/clip/__init__.py, slapjax/clip/tokenizer.py and slapjax/export/__init__.py).

What it reproduces (the export's head.json and preprocess.json spell out the numbers):

* images: 8-bit RGB (a path or PIL image of another mode or bit depth is read by
  `slapjax.images.rgb8`: 16-bit scaled to its high byte, [0, 1] floats to round(v * 255),
  others refused with `UnsupportedImage`), resized with PIL bicubic so the shorter side is
  the model's size, centre cropped to a square, /255 in float32, normalised with CLIP's
  mean and std. This is CLIP's own preprocessing and the one `python -m data_pipeline
  prepare` used to cut the training frames, which were stored already square at the model's
  size; an image already at that size is not resampled at all, so it gives exactly the
  trainer's numbers.
* text: tokenized by the trainer's tokenizer itself, so training and serving read the same
  ids: cleaned (ftfy, HTML entities, whitespace, lower case), CLIP BPE, start and end tokens
  (a literal "<|endoftext|>" in a task is text, not a special id), truncated to the context
  length, zero padded. Every distinct string is embedded once and cached for the life of the
  predictor, as the trainer caches its frozen E_L. A task that is empty once cleaned ("",
  spaces, "&nbsp;") is refused with a ValueError naming its position (`check_tasks`).
* both embeddings L2-normalised, e / (|e| + 1e-6), then the head: its first layer is one
  Linear over [e_v, e_l] split in an image part (with the bias) and a text part, so every
  image is paired with every task by a broadcast add.

`predict(images, tasks)`: `tasks` is one list of strings asked of every image (the result
is the full [B, T] grid), or one list per image, all of the same length.

Mixture exports (head.json `"modes": K`, K > 1; exports without the field have one mode):
the head gives K weighted regions per (image, task). `predict_modes` returns them as tensors
in the head's order, weight [B, T, K] (softmax, summing to 1), mean [B, T, K, 3], sigma
[B, T, K], for every K (K = 1: weight 1 and a length-1 mode axis); `predict_mixture` returns
per image and per task the list `[(weight, mean [3], sigma), ...]` sorted by decreasing
weight (ties keep the head's order). `predict` returns, for K > 1, the mixture's
moment-matched single region (`moment_match`), in today's shapes; for K = 1 it is the head's
region itself, exactly as before.

Heading exports (head.json `"heading"`, a run trained with `model.heading`): the head also
says which way to face in each region, a von Mises over the yaw in the image's egocentric
frame. `predict_heading(images, tasks)` gives (mean [B, T], kappa [B, T]), [B, T, K] per mode
for a mixture; `heading` says whether the export has one. Everything else answers as without.

`predict_each(images, task_lists)` is the service's batched entry point: one forward pass for
images that each ask their own list, of any length. `text_cache` (any mutable mapping, e.g. a
bounded LRU) replaces the default unbounded dict of task embeddings.

Loading checks the folder against its manifest.json (file sizes and sha256) first, so a
truncated, edited or missing file is reported by name before anything is parsed, then every
tensor of both weight files (CLIP too) for NaN and infinity, naming the file and tensor. No
region with a non-finite mean or sigma is ever returned: `NonFiniteError` names the image and
the task instead.
"""

from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import transformers

from slapjax.clip import tokenizer as clip_tokenizer

# The folder's names and checks, and the inputs' rules, shared with the ONNX predictor (numpy
# and PIL only); imported by name here, so `tp.ExportError`, `tp.check_tasks`, ... stay.
from slapjax.export.export_folder import (  # noqa: F401
    CLIP_DIR,
    FORMAT,
    FORMAT_VERSION,
    HEAD_JSON,
    HEAD_WEIGHTS,
    HEADING_LAYOUT,
    MANIFEST,
    MODE_LAYOUT,
    PREPROCESS_JSON,
    README,
    REQUIRED_FILES,
    RESIZE_MODE,
    ExportError,
    NonFiniteError,
    as_arrays,
    check_export,
    check_preprocess,
    check_tasks,
    clean_text,
    field,
    head_heading,
    head_modes,
    read_images,
    read_json,
    refuse_non_finite,
    sha256_file,
    sorted_modes,
    square_crop,
    task_grid,
)

ACTIVATIONS = {"gelu_tanh": lambda x: F.gelu(x, approximate="tanh"), "gelu": F.gelu}

# =============================================================================
# The head
# =============================================================================


class AffordanceHead(torch.nn.Module):
    """A_theta in torch, parameter names as in head.safetensors (see head.json).

    `modes` = 1: `out` has 4 outputs, forward gives (mean, sigma). `modes` = K > 1: `out` has
    K * 5 outputs (`MODE_LAYOUT`), forward gives (weight, mean, sigma) with a mode axis.
    `heading_eps` (head.json's "heading"; None: none): a Linear `heading` of 3 outputs per
    region (`HEADING_LAYOUT`), answered by forward(..., with_heading=True).
    """

    def __init__(
        self,
        embedding_dim: int,
        width: int,
        depth: int,
        sigma_min: float,
        layer_norm_eps: float,
        activation: str = "gelu_tanh",
        modes: int = 1,
        heading_eps: float | None = None,
    ):
        super().__init__()
        self.sigma_min = float(sigma_min)
        self.modes = int(modes)
        self.heading_eps = heading_eps
        self.act = ACTIVATIONS[activation]
        # One Linear over [e_v, e_l], split: the image part holds the bias.
        self.in_image = torch.nn.Linear(embedding_dim, width)
        self.in_text = torch.nn.Linear(embedding_dim, width, bias=False)
        self.norm_0 = torch.nn.LayerNorm(width, eps=layer_norm_eps)
        self.hidden = [f"dense_{i}" for i in range(1, depth - 1)]
        for i in range(1, depth - 1):
            self.add_module(f"dense_{i}", torch.nn.Linear(width, width))
            self.add_module(f"norm_{i}", torch.nn.LayerNorm(width, eps=layer_norm_eps))
        self.out = torch.nn.Linear(width, 4 if self.modes == 1 else 5 * self.modes)
        if heading_eps is not None:
            self.heading = torch.nn.Linear(width, 3 * self.modes)

    def forward(self, e_v: torch.Tensor, e_l: torch.Tensor, with_heading: bool = False):
        """e_v [B, D], e_l [B, T, D] (normalised) -> mean [B, T, 3], sigma [B, T].

        With K > 1 modes: weight [B, T, K] (softmax), mean [B, T, K, 3], sigma [B, T, K].
        `with_heading`: (those outputs, heading [B, T, 2] or [B, T, K, 2] of (mean yaw, kappa)).
        """
        h = self.in_image(e_v)[:, None, :] + self.in_text(e_l)
        h = self.act(self.norm_0(h))
        for i in range(1, len(self.hidden) + 1):
            h = self.act(getattr(self, f"norm_{i}")(getattr(self, f"dense_{i}")(h)))
        out = self.out(h)
        if self.modes == 1:
            outputs = (out[..., :3], F.softplus(out[..., 3]) + self.sigma_min)
        else:
            out = out.reshape(*out.shape[:-1], self.modes, 5)
            weight = torch.softmax(out[..., 0], dim=-1)
            outputs = (weight, out[..., 1:4], F.softplus(out[..., 4]) + self.sigma_min)
        if not with_heading:
            return outputs
        if self.heading_eps is None:
            raise ValueError("with_heading: this export has no heading (head.json)")
        raw = self.heading(h).reshape(*h.shape[:-1], self.modes, 3)
        # The direction's angle is that of (x, y) however it is scaled: atan2 of the raw pair
        # is the normalised pair's (the JAX head normalises by sqrt(x^2 + y^2 + eps^2)).
        mean = torch.atan2(raw[..., 1], raw[..., 0])
        heading = torch.stack([mean, F.softplus(raw[..., 2])], dim=-1)
        return outputs, heading[..., 0, :] if self.modes == 1 else heading


def moment_match(weight, mean, sigma) -> tuple[torch.Tensor, torch.Tensor]:
    """A mixture's single isotropic region: weight [..., K], mean [..., K, 3], sigma [..., K]
    -> mean [..., 3] = sum_k w_k mean_k and sigma [...] with
    sigma^2 = sum_k w_k (sigma_k^2 + |mean_k,xy - mean_xy|^2 / 2)

    (the ground-plane covariance matched by its average variance per axis, half the trace);
    `slapjax.run.Run.predict` and the data's single-Gaussian fields use the same rule.
    """
    centre = (weight[..., None] * mean).sum(dim=-2)
    offset = mean[..., :2] - centre[..., None, :2]
    variance = (weight * (sigma**2 + 0.5 * (offset**2).sum(dim=-1))).sum(dim=-1)
    return centre, variance.sqrt()


def check_finite(path: Path, name: str, value: torch.Tensor) -> None:
    """ExportError naming the file and the tensor when `value` holds a NaN or an infinity."""
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise ExportError(
            f"{path}: tensor {name!r} holds {bad} non-finite value(s) (NaN or infinity) of "
            f"{value.numel()}; this export cannot predict"
        )


def check_finite_file(path: Path) -> None:
    """Every tensor of a safetensors file finite, read one tensor at a time (memory-mapped)."""
    from safetensors import safe_open

    try:
        handle = safe_open(str(path), framework="pt")
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise ExportError(f"{path}: cannot be read as safetensors ({e})") from None
    with handle:
        for name in handle.keys():
            check_finite(path, name, handle.get_tensor(name))


def load_head(folder: Path, spec: dict) -> AffordanceHead:
    from safetensors.torch import load_file

    source = folder / HEAD_JSON
    depth = field(spec, "depth", int, source)
    if depth < 2:
        raise ExportError(f"{source}: field 'depth' must be >= 2, got {depth}")
    activation = field(spec, "activation", str, source)
    if activation not in ACTIVATIONS:
        raise ExportError(
            f"{source}: unknown activation {activation!r} (known: {', '.join(ACTIVATIONS)})"
        )
    head = AffordanceHead(
        embedding_dim=field(spec, "embedding_dim", int, source),
        width=field(spec, "width", int, source),
        depth=depth,
        sigma_min=field(spec, "sigma_min", (int, float), source),
        layer_norm_eps=field(spec, "layer_norm_eps", (int, float), source),
        activation=activation,
        modes=head_modes(spec, source),
        heading_eps=head_heading(spec, source),
    )
    path = folder / HEAD_WEIGHTS
    try:
        tensors = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise ExportError(f"{path}: cannot be read as safetensors ({e})") from None
    expected = head.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ExportError(
            f"{path}: does not match {HEAD_JSON} (missing {missing}, unexpected {unexpected})"
        )
    for name, value in tensors.items():
        if tuple(value.shape) != tuple(expected[name].shape):
            raise ExportError(
                f"{path}: {name} has shape {tuple(value.shape)}, {HEAD_JSON} implies "
                f"{tuple(expected[name].shape)}"
            )
        check_finite(path, name, value)
    head.load_state_dict({k: v.float() for k, v in tensors.items()})
    return head.eval()


# =============================================================================
# The predictor
# =============================================================================


class SlapPredictor:
    """An export loaded in torch: `predict(images, tasks) -> (mean [B, T, 3], sigma [B, T])`."""

    def __init__(
        self,
        clip_model,
        tokenizer,
        head: AffordanceHead,
        preprocess: dict,
        device,
        text_cache: MutableMapping[str, torch.Tensor] | None = None,
    ):
        self.clip = clip_model
        self.tokenizer = tokenizer
        self.head = head
        self.preprocess = preprocess
        self.device = torch.device(device)
        self.image_size = int(preprocess["image_size"])
        self.context_length = int(preprocess["text"]["context_length"])
        self.norm_eps = float(preprocess["embeddings"]["eps"])
        self._mean = torch.tensor(preprocess["mean"], dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(preprocess["std"], dtype=torch.float32).view(1, 3, 1, 1)
        # Task string -> normalised embedding: a dict kept for life, or the caller's mapping.
        self._text: MutableMapping[str, torch.Tensor] = {} if text_cache is None else text_cache

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_export(
        cls,
        folder,
        device: str | torch.device = "cpu",
        verify_checksums: bool = True,
        text_cache: MutableMapping[str, torch.Tensor] | None = None,
    ) -> SlapPredictor:
        """Loads an export folder; ExportError names any missing, bad or corrupted file.

        ValueError when this machine has no `device` (e.g. "cuda" without CUDA).
        """
        device = resolve_device(device)
        folder = Path(folder)
        check_export(folder, verify_checksums=verify_checksums)
        head_spec = read_json(folder, HEAD_JSON)
        pre = read_json(folder, PREPROCESS_JSON)
        check_preprocess(pre, folder / PREPROCESS_JSON)
        head = load_head(folder, head_spec)

        clip_dir = folder / CLIP_DIR
        # Every CLIP tensor, not only the head's: a NaN anywhere in a tower makes every
        # embedding NaN, and transformers loads it without a word.
        check_finite_file(clip_dir / "model.safetensors")
        try:
            clip_model, info = transformers.CLIPModel.from_pretrained(
                clip_dir, output_loading_info=True
            )
        except Exception as e:
            raise ExportError(f"{clip_dir}: transformers cannot load this CLIP ({e})") from None
        bad = {k: v for k, v in info.items() if k != "error_msgs" and v}
        if bad or info.get("error_msgs"):
            raise ExportError(f"{clip_dir / 'model.safetensors'}: does not fit config.json {bad}")
        # The trainer's tokenizer, not transformers' (which differs on some strings); the
        # export's tokenizer.json stays for other readers. FileNotFoundError when the
        # open-clip-torch wheel with the BPE file is not installed.
        tokenizer = clip_tokenizer.default_tokenizer()

        config = clip_model.config
        if config.text_config.vocab_size != tokenizer.vocab_size:
            raise ExportError(
                f"{clip_dir / 'config.json'}: vocab_size {config.text_config.vocab_size}, the "
                f"trainer's tokenizer has {tokenizer.vocab_size} tokens"
            )
        dim = config.projection_dim
        if head.in_image.in_features != dim:
            raise ExportError(
                f"{folder / HEAD_JSON}: embedding_dim {head.in_image.in_features} differs from "
                f"the CLIP projection_dim {dim} in {clip_dir / 'config.json'}"
            )
        if pre["image_size"] != config.vision_config.image_size:
            raise ExportError(
                f"{folder / PREPROCESS_JSON}: image_size {pre['image_size']} differs from "
                f"{config.vision_config.image_size} in {clip_dir / 'config.json'}"
            )
        clip_model.eval().to(device)
        return cls(clip_model, tokenizer, head.to(device), pre, device, text_cache=text_cache)

    # ------------------------------------------------------------------ towers

    def pixels(self, images) -> torch.Tensor:
        """Images (see `as_arrays`) -> CLIP-normalised float32 [B, 3, S, S] on the device."""
        arrays = [square_crop(a, self.image_size) for a in as_arrays(images)]
        x = torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).float() / 255.0
        return ((x - self._mean) / self._std).to(self.device)

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x / (torch.linalg.vector_norm(x, dim=-1, keepdim=True) + self.norm_eps)

    @staticmethod
    def _features(out) -> torch.Tensor:
        # transformers 5 returns a model output whose pooler_output is the projection;
        # earlier versions return the tensor itself.
        return out if isinstance(out, torch.Tensor) else out.pooler_output

    @torch.inference_mode()
    def image_embeddings(self, images, batch_size: int = 64) -> torch.Tensor:
        """Normalised E_V embeddings [B, D]."""
        pixels = self.pixels(images)
        out = [
            self._features(self.clip.get_image_features(pixel_values=pixels[i : i + batch_size]))
            for i in range(0, len(pixels), batch_size)
        ]
        return self._normalize(torch.cat(out).float())

    def token_ids(self, texts: Sequence[str]) -> torch.Tensor:
        """Token ids [N, context], made by the trainer's tokenizer itself (zero padded)."""
        ids = self.tokenizer([str(t) for t in texts], self.context_length)
        return torch.from_numpy(ids.astype(np.int64))

    @torch.inference_mode()
    def text_embeddings(self, texts: Sequence[str], batch_size: int = 256) -> torch.Tensor:
        """Normalised E_L embeddings [N, D]; each distinct string runs the tower once.

        ValueError naming `texts[i]` when one is empty once cleaned (see `check_tasks`).
        """
        texts = check_tasks(texts, "texts")
        # Held here for this call, so a bounded cache may evict while the call fills it.
        found = {t: self._text[t] for t in dict.fromkeys(texts) if t in self._text}
        missing = [t for t in dict.fromkeys(texts) if t not in found]
        for i in range(0, len(missing), batch_size):
            chunk = missing[i : i + batch_size]
            ids = self.token_ids(chunk).to(self.device)
            emb = self._normalize(self._features(self.clip.get_text_features(input_ids=ids)))
            fresh = dict(zip(chunk, emb.float(), strict=True))
            found.update(fresh)
            self._text.update(fresh)
        return torch.stack([found[t] for t in texts])

    # ------------------------------------------------------------------ regions

    @property
    def modes(self) -> int:
        """K, the regions the head gives per (image, task): head.json's "modes", else 1."""
        return self.head.modes

    def _head_grid(self, images, tasks, with_heading: bool = False) -> tuple:
        """The head on the [B, T] grid of `predict` (its outputs, checked finite; with
        `with_heading`, (outputs, heading))."""
        images = read_images(images)
        grid = task_grid(tasks, len(images))
        e_v = self.image_embeddings([array for array, _ in images])
        flat = [t for row in grid for t in row]
        e_l = self.text_embeddings(flat).view(len(grid), len(grid[0]), -1)
        if not with_heading:
            out = self.head(e_v, e_l)
            _refuse_non_finite(out, grid, [path for _, path in images])
            return out
        out, heading = self.head(e_v, e_l, with_heading=True)
        # The heading reads the regions' last hidden layer: finite regions, finite heading.
        _refuse_non_finite(out, grid, [path for _, path in images])
        return out, heading

    @torch.inference_mode()
    def predict(self, images, tasks) -> tuple[torch.Tensor, torch.Tensor]:
        """mean [B, T, 3] (metres, egocentric: x forward, y left, z up) and sigma [B, T] (metres).

        `tasks`: a string, a list of T strings asked of every image, or a list of B lists of T
        strings (one per image). ValueError for an empty task (naming its position);
        NonFiniteError, naming the image and the task, instead of a NaN or infinite region.
        A mixture export (K > 1 modes) answers each mixture's moment-matched region.
        """
        out = self._head_grid(images, tasks)
        return out if self.modes == 1 else moment_match(*out)

    @property
    def heading(self) -> bool:
        """Whether the export answers headings (head.json's "heading")."""
        return self.head.heading_eps is not None

    @torch.inference_mode()
    def predict_heading(self, images, tasks) -> tuple[torch.Tensor, torch.Tensor]:
        """Which way to face in every region: mean yaw [B, T] (radians in (-pi, pi], the
        image's egocentric frame: 0 is forward, pi / 2 left) and the von Mises kappa [B, T]
        (>= 0); [B, T, K] per mode for a mixture export. ValueError for an export without
        a heading; `tasks` and the other errors as for `predict`."""
        if not self.heading:
            raise ValueError("predict_heading: this export has no heading (head.json)")
        _, heading = self._head_grid(images, tasks, with_heading=True)
        return heading[..., 0], heading[..., 1]

    @torch.inference_mode()
    def predict_modes(self, images, tasks) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every mode, in the head's order: weight [B, T, K] (summing to 1 over K), mean
        [B, T, K, 3] and sigma [B, T, K]; for K = 1 weight 1 and `predict`'s region.

        `tasks` and the errors as for `predict`.
        """
        return with_mode_axis(self._head_grid(images, tasks))

    def predict_mixture(self, images, tasks) -> list[list[list[tuple[float, np.ndarray, float]]]]:
        """Per image, per task: `[(weight, mean [3], sigma), ...]`, by decreasing weight.

        The modes of `predict_modes` as plain numbers (numpy float32 means); for K = 1 one
        `(1.0, mean, sigma)` per task. `tasks` and the errors as for `predict`.
        """
        weight, mean, sigma = (t.cpu().numpy() for t in self.predict_modes(images, tasks))
        return [
            [sorted_modes(w, m, s) for w, m, s in zip(*rows, strict=True)]
            for rows in zip(weight, mean, sigma, strict=True)
        ]

    def predict_fused(
        self, images, poses, tasks, *, rule: str = "product", confidence=None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """N views of one place fused in the poses' frame: weight [T, M], mean [T, M, 3],
        sigma [T, M] (float32, on the CPU).

        images: N images as `predict`'s; poses [N, 4, 4]: T_ref_cam, image i's upright camera
        (x right, y down, z forward) in one gravity-aligned frame of the caller's, +z up
        (docs/conventions.md, "Fusing views"). K = 1: the product of the views' Gaussians
        (M = 1); K > 1: every view's modes with their weights renormalised (M = N K). The
        same fusion as `slapjax.run.Run.predict_fused` (`slapjax/fusion.py`, NumPy only: it is
        imported here, so a service that vendors this file and calls this method vendors
        fusion.py and geometry.py too). `tasks` and the errors as for `predict`; ValueError
        for poses of the wrong shape or count. `rule` and `confidence` pick the views that
        enter, as in `Run.predict_fused` (`fusion.RULES`).
        """
        from slapjax import fusion

        out = (t.cpu().numpy() for t in self.predict_modes(images, tasks))
        fused = fusion.fuse(*out, poses, rule=rule, confidence=confidence)
        return tuple(torch.from_numpy(x) for x in fused)

    @torch.inference_mode()
    def predict_each(
        self, images, task_lists: Sequence[Sequence[str]], with_heading: bool = False
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """One forward pass for B images, image b asking its own `task_lists[b]` (any length).

        B pairs (mean [T_b, 3], sigma [T_b]): the rows `predict(image_b, task_lists[b])` gives,
        up to float32 rounding (GEMMs of other shapes). A service's batch of requests. A
        mixture export (K > 1) gives B triples (weight [T_b, K], mean [T_b, K, 3], sigma
        [T_b, K]) instead: `predict_modes`' rows, in the head's order.
        The same errors as `predict` (the first bad pair of the batch is named).
        `with_heading` (a heading export): each tuple ends with heading [T_b, 2] (or
        [T_b, K, 2]): (mean yaw, kappa) per region (mode), as `predict_heading`.
        """
        rows = [[row] if isinstance(row, str) else list(row) for row in task_lists]
        if any(not row for row in rows):
            raise ValueError("predict_each needs at least one task string for every image")
        rows = [check_tasks(row, f"task_lists[{b}]") for b, row in enumerate(rows)]
        images = read_images(images)
        e_v = self.image_embeddings([array for array, _ in images])
        if len(rows) != len(e_v):
            raise ValueError(f"predict_each got {len(e_v)} images and {len(rows)} task lists")
        width = max(len(row) for row in rows)
        # The head sees each (image, task) pair on its own, so short rows are padded with
        # their own first task (already embedded) and the padding is cut off again.
        grid = [row + row[:1] * (width - len(row)) for row in rows]
        e_l = self.text_embeddings([t for row in grid for t in row]).view(len(grid), width, -1)
        out, heading = (
            self.head(e_v, e_l, with_heading=True) if with_heading else (self.head(e_v, e_l), None)
        )
        _refuse_non_finite(out, rows, [path for _, path in images])  # heading: as _head_grid
        if heading is not None:
            out = (*out, heading)
        return [tuple(t[b, : len(row)] for t in out) for b, row in enumerate(rows)]


def resolve_device(device: str | torch.device) -> torch.device:
    """`device` as a torch.device; ValueError in one line when this machine has none such."""
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device {str(device)!r}: not a torch device ({e})") from None
    backend = {"cuda": torch.cuda, "mps": torch.backends.mps}.get(resolved.type)
    if backend is not None and not backend.is_available():
        raise ValueError(
            f"device {str(device)!r}: {resolved.type} is not available on this machine "
            f"(torch {torch.__version__}); use --device cpu"
        )
    if resolved.type == "cuda" and (resolved.index or 0) >= torch.cuda.device_count():
        raise ValueError(
            f"device {str(device)!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    return resolved


def with_mode_axis(out: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """The head's outputs as (weight [.., K], mean [.., K, 3], sigma [.., K]) for every K."""
    if len(out) == 3:
        return out
    mean, sigma = out
    return torch.ones_like(sigma)[..., None], mean[..., None, :], sigma[..., None]


def _refuse_non_finite(out: tuple, rows: list[list[str]], paths: list[str | None]) -> None:
    """`export_folder.refuse_non_finite` after a check on the device: the outputs come to the
    CPU only when some value is not finite (to name the first bad pair)."""
    sigma = out[-1]
    shape = tuple(sigma.shape[:2])
    finite = torch.ones(shape, dtype=torch.bool, device=sigma.device)  # [B, T]
    for value in out:
        finite &= torch.isfinite(value).reshape(*shape, -1).all(dim=-1)
    if not bool(finite.all()):
        refuse_non_finite(tuple(value.cpu().numpy() for value in out), rows, paths)
