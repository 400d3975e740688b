"""A trained SLAP run folder as one object: images and task strings in, regions out.

    run = Run.from_workdir("runs/synthetic")            # latest step; step=N for another
    mu, sigma = run.predict(images_uint8, ["turn on the stove", "wash the dishes"])
    # mu [B, T, 3] in each image's egocentric frame (x forward, y left, z up), sigma [B, T]

A mixture run (`model.modes` = K > 1) answers the same way from `predict` (each
mixture's moment-matched region) and its modes from `predict_modes`:

    weights, mu, sigma = run.predict_modes(images_uint8, texts)
    # weights [B, T, K] (sum to 1), mu [B, T, K, 3], sigma [B, T, K]; K = 1: weight 1

A run trained with `model.heading` also answers which way to face in each region (per mode
for K > 1), a von Mises over the yaw in each image's egocentric frame:

    mean, kappa = run.predict_heading(images_uint8, texts)
    # mean [B, T] (radians, (-pi, pi], 0 = the image's forward x), kappa [B, T] (>= 0);
    # K > 1: [B, T, K], one per mode of `predict_modes`

Several views of one place, with each camera's pose in one frame of the caller's (a robot
turning on the spot, T_ref_cam [N, 4, 4]), fused into one answer in that frame
(`slapjax.fusion`: the product of the views' Gaussians, or for K > 1 their modes merged):

    weights, mu, sigma = run.predict_fused(images_uint8, poses, texts)
    # weights [T, M], mu [T, M, 3] in the poses' frame, sigma [T, M]; M = 1 for K = 1

Every image is paired with every string (the head's pair grid), so one call
answers "where are these T tasks, seen from these B images". Text embeddings
are cached per distinct string (`text_cache.Strings`): E_L is frozen, so a
string is embedded once for the life of the object, by a text tower jitted
once per CLIP config. The image tower and the head run in one jitted function,
compiled once per batch shape.

Evaluation, export, navigation and the predictor (`predictor.SlapModel`) all
load runs here; the folder's layout and its reader are `slapjax.checkpoints`.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from slapjax import checkpoints, fusion, regions, text_cache
from slapjax import model as model_lib
from slapjax.clip import tokenizer as clip_tokenizer

RunError = checkpoints.RunError


def check_texts(texts, name: str) -> list[str]:
    """`texts` as a list; ValueError naming `name[i]` for one with no text once cleaned.

    "", spaces or "&nbsp;" would embed the start and end tokens alone, and the head would
    still answer a confident region for them. The rule is the torch predictor's.
    """
    texts = list(texts)
    for i, text in enumerate(texts):
        if not isinstance(text, str) or not clip_tokenizer.clean(text):
            raise ValueError(
                f"{name}[{i}]: empty or only whitespace ({text!r}); a task must be some text"
            )
    return texts


class Run:
    """Wraps (config, clip_config, params) of a run; see the module docstring."""

    # Pairs per call of the head in `pairs`: every call is padded to it, so it compiles once.
    PAIR_CHUNK = 2048

    def __init__(
        self, config, clip_config, params, step: int | None = None, workdir: str | None = None
    ):
        self.config = config
        self.step = step  # the checkpoint step, when loaded from a run
        self.workdir = workdir  # the run folder, when loaded from one
        self.clip_config = clip_config
        self.params = params
        self.head = model_lib.head_from_config(config)
        self.modes = self.head.modes  # K: mixture components per task region (1: one region)
        self.image_size = int(clip_config.vision.image_size)
        self._texts = text_cache.Strings(params["clip"], clip_config)
        modes = self.modes

        def _outputs(params, images, e_l):
            e_v = model_lib.image_embeddings(params["clip"], clip_config, images)
            # The same T strings for every image: broadcast to the [B, T, D] pair grid.
            e_l = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
            return self.head.apply({"params": params["head"]}, e_v, e_l)

        def _pair_outputs(p, v, t):  # one text per image: the head on a [P, 1] grid
            return self.head.apply({"params": p}, v, t[:, None, :])

        def _regions(fn):  # (mu, sigma): the head's own for K = 1, moment-matched for K > 1
            if modes == 1:
                return fn
            return lambda *a: regions.mixture_moments(*model_lib.mixture_outputs(fn(*a), modes))

        def _modes(fn):
            return lambda *a: model_lib.mixture_outputs(fn(*a), modes)

        def _heading_outputs(params, images, e_l):
            e_v = model_lib.image_embeddings(params["clip"], clip_config, images)
            e_l = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
            return self.head.apply({"params": params["head"]}, e_v, e_l, with_heading=True)[1]

        def _pair_heading(p, v, t):
            return (self.head.apply({"params": p}, v, t[:, None, :], with_heading=True)[1],)

        self.heading = bool(self.head.heading)  # whether the run answers headings
        self._predict_heading = jax.jit(_heading_outputs)
        self._pairs_heading = jax.jit(_pair_heading)
        self._predict = jax.jit(_regions(_outputs))
        self._predict_modes = jax.jit(_modes(_outputs))
        self._pairs = jax.jit(_regions(_pair_outputs))
        self._pairs_modes = jax.jit(_modes(_pair_outputs))

    @classmethod
    def from_workdir(cls, workdir: str, step: int | None = None) -> Run:
        """Loads a run folder written by `python -m slapjax train` (latest step by default).

        Every file read is checked against the step's checksums first: a damaged newest step
        is named on stderr and the newest intact one loaded. Raises RunError (no config.json,
        no checkpoint, no intact one; CheckpointCorrupt names a damaged file of `step`).
        """
        workdir = os.path.abspath(workdir)
        config, clip_config, params, step = checkpoints.restore(workdir, step)
        return cls(config, clip_config, params, step=step, workdir=workdir)

    def text_embeddings(self, texts) -> np.ndarray:
        """Normalised E_L embeddings [T, D] of `texts`, embedding only the new strings.

        ValueError naming `texts[i]` when one is empty once cleaned (see `check_texts`).
        """
        return self._texts(check_texts(texts, "texts"))

    def predict(self, images_uint8, texts) -> tuple[np.ndarray, np.ndarray]:
        """Regions of every text for every image: mu [B, T, 3] (ego, metres), sigma [B, T].

        images_uint8: [B, H, W, 3] uint8 (resized to the tower's size if needed),
        or one [H, W, 3] image (then B = 1). A mixture run (K > 1) answers each mixture's
        moment-matched region (`regions.mixture_moments`); its modes are `predict_modes`.
        """
        mu, sigma = self._predict(self.params, *self._inputs(images_uint8, texts))
        return np.asarray(mu, np.float32), np.asarray(sigma, np.float32)

    def predict_modes(self, images_uint8, texts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mixture of every text for every image: weights [B, T, K] (summing to 1),
        mu [B, T, K, 3] (ego, metres), sigma [B, T, K]; for every K (K = 1: weight 1).

        The inputs as `predict`'s.
        """
        out = self._predict_modes(self.params, *self._inputs(images_uint8, texts))
        return tuple(np.asarray(x, np.float32) for x in out)

    def predict_heading(self, images_uint8, texts) -> tuple[np.ndarray, np.ndarray]:
        """Which way to face in every region: mean yaw [B, T] (ego frame, radians in
        (-pi, pi]) and kappa [B, T] of a von Mises; [B, T, K] for a mixture run (per mode, as
        `predict_modes`). The inputs as `predict`'s; RunError for a run without a heading.
        """
        self._require_heading()
        heading = self._predict_heading(self.params, *self._inputs(images_uint8, texts))
        mean, kappa = model_lib.heading_angles(np.asarray(heading, np.float32))
        return mean.astype(np.float32), kappa.astype(np.float32)

    def _require_heading(self) -> None:
        if not self.heading:
            where = f"{self.workdir}: " if self.workdir else ""
            raise RunError(
                f"{where}this run has no heading (trained without model.heading); retrain "
                "with --set model.heading=true on a dataset with headings"
            )

    def predict_fused(
        self, images_uint8, poses, texts, *, rule: str = "product", confidence=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """N views of one place fused: weights [T, M], mu [T, M, 3], sigma [T, M].

        images_uint8 [N, H, W, 3] as `predict`'s; poses [N, 4, 4]: T_ref_cam of each image's
        upright camera in one gravity-aligned frame of the caller's (docs/conventions.md,
        "Fusing views"); the answer is in that frame. K = 1: the product of the views'
        Gaussians (M = 1); K > 1: every view's modes, weights renormalised (M = N K).
        `rule`: which views enter (`fusion.RULES`: "product" all of them, "in_view" those whose
        prediction lies in their field of view, "consensus" those that agree most, "familiar"
        the one of highest `confidence` [N], e.g. `navigation.familiar.Familiarity`'s).
        """
        return fusion.fuse(
            *self.predict_modes(images_uint8, texts), poses, rule=rule, confidence=confidence
        )

    def _inputs(self, images_uint8, texts):
        """(images [B, H, W, 3], e_l [T, D]) on the device, checked."""
        images = np.asarray(images_uint8)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B, H, W, 3] uint8, got shape {images.shape}")
        if images.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got {images.dtype}")
        if isinstance(texts, str):
            texts = [texts]
        if len(texts) == 0:
            raise ValueError("predict needs at least one task string")
        e_l = self.text_embeddings(texts)  # refuses an empty task, naming texts[i]
        return jnp.asarray(images), jnp.asarray(e_l)

    def pairs(self, e_v, e_l, head=None) -> tuple[np.ndarray, np.ndarray]:
        """The head on P (image [P, D], text [P, D]) embedding pairs -> mu [P, 3], sigma [P].

        For evaluation, which embeds every image once and pairs it with chosen texts. A
        mixture run answers the moment-matched regions, as `predict` does. `head`: head
        parameters to use instead of the run's (the online adapter's newer ones).
        """
        return self._chunked(self._pairs, e_v, e_l, ((3,), ()), head)

    def pairs_modes(self, e_v, e_l) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`pairs`' mixtures: weights [P, K], mu [P, K, 3], sigma [P, K] (K = 1: weight 1)."""
        k = self.modes
        return self._chunked(self._pairs_modes, e_v, e_l, ((k,), (k, 3), (k,)))

    def pairs_heading(self, e_v, e_l) -> np.ndarray:
        """`pairs`' headings: [P, 3] (cos, sin, kappa) per pair, [P, K, 3] for a mixture run
        (per mode of `pairs_modes`). RunError for a run without a heading."""
        self._require_heading()
        shape = (3,) if self.modes == 1 else (self.modes, 3)
        return self._chunked(self._pairs_heading, e_v, e_l, (shape,))[0]

    def _chunked(self, fn, e_v, e_l, shapes, head=None):
        """`fn`'s outputs on the pairs, PAIR_CHUNK at a time (each call padded to it, so it
        compiles once); `shapes` are the outputs' shapes per pair, for P = 0. `head`: the
        head parameters (default: the run's)."""
        head = self.params["head"] if head is None else head
        parts = [[] for _ in shapes]
        for start in range(0, len(e_v), self.PAIR_CHUNK):
            v = e_v[start : start + self.PAIR_CHUNK]
            t = e_l[start : start + self.PAIR_CHUNK]
            pad = self.PAIR_CHUNK - len(v)
            v = np.pad(v, ((0, pad), (0, 0)))
            t = np.pad(t, ((0, pad), (0, 0)))
            for part, out in zip(parts, fn(head, v, t), strict=True):
                part.append(np.asarray(out)[: len(v) - pad, 0])
        if not parts[0]:
            return tuple(np.zeros((0, *shape), np.float32) for shape in shapes)
        return tuple(np.concatenate(part) for part in parts)
