"""A trained SLAP run folder as one object: images and task strings in, regions out.

    run = Run.from_workdir("runs/synthetic")
    mu, sigma = run.predict(images_uint8, ["turn on the stove", "wash the dishes"])
    # mu [B, T, 3] in each image's egocentric frame (x forward, y left, z up), sigma [B, T]

Every image is paired with every string (the head's pair grid), so one call
answers "where are these T tasks, seen from these B images". Text embeddings
are cached per distinct string: E_L is frozen, so a string is embedded once
for the life of the object. The image tower and the head run in one jitted
function, compiled once per batch shape.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from slapjax import model as model_lib
from slapjax import text_cache, train


class Run:
    """Wraps (config, clip_config, params) of a run; see the module docstring."""

    def __init__(self, config, clip_config, params, step: int | None = None):
        self.config = config
        self.step = step  # the checkpoint step, when loaded from a run
        self.clip_config = clip_config
        self.params = params
        self.head = model_lib.head_from_config(config)
        self.image_size = int(clip_config.vision.image_size)
        self._text: dict[str, np.ndarray] = {}

        def _predict(params, images, e_l):
            e_v = model_lib.image_embeddings(params["clip"], clip_config, images)
            # The same T strings for every image: broadcast to the [B, T, D] pair grid.
            e_l = jnp.broadcast_to(e_l[None], (images.shape[0], *e_l.shape))
            return self.head.apply({"params": params["head"]}, e_v, e_l)

        self._predict = jax.jit(_predict)

    @classmethod
    def from_workdir(cls, workdir: str, step: int | None = None) -> Run:
        """Loads a run folder written by `python -m slapjax train` (latest step by default)."""
        if step is None:
            step = ocp.CheckpointManager(
                os.path.join(os.path.abspath(workdir), "checkpoints")
            ).latest_step()
        return cls(*train.load_params(workdir, step), step=step)

    def text_embeddings(self, texts) -> np.ndarray:
        """Normalised E_L embeddings [T, D] of `texts`, embedding only the new strings."""
        texts = [str(t) for t in texts]
        missing = list(dict.fromkeys(t for t in texts if t not in self._text))
        if missing:
            emb = text_cache.embed_strings(
                self.params["clip"], self.clip_config, missing, progress=False
            )
            self._text.update(zip(missing, emb, strict=True))
        return np.stack([self._text[t] for t in texts]).astype(np.float32)

    def predict(self, images_uint8, texts) -> tuple[np.ndarray, np.ndarray]:
        """Regions of every text for every image: mu [B, T, 3] (ego, metres), sigma [B, T].

        images_uint8: [B, H, W, 3] uint8 (resized to the tower's size if needed),
        or one [H, W, 3] image (then B = 1).
        """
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
        e_l = self.text_embeddings(texts)
        mu, sigma = self._predict(self.params, jnp.asarray(images), jnp.asarray(e_l))
        return np.asarray(mu, np.float32), np.asarray(sigma, np.float32)
