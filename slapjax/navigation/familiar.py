"""How familiar a view is to a run: the confidence of `--fusion familiar`.

A trained run answers well from views like those it was trained on and badly from others
(README, "Views from anywhere": on the robot's views its nearest training image in its own
E_V was taken a median 2.5 m away, against 0.04 m for a held-out still frame). So a robot
that looks around can trust the view that looks most like a training image. `Familiarity`
embeds the run's training images once (its own E_V, the records of its kitchens outside
the held-out blocks, read from `config.data.dir`), and scores views by the largest cosine
similarity of their embedding to those (`slapjax.fusion.familiarity`).
"""

from __future__ import annotations

import jax
import numpy as np

from slapjax import fusion
from slapjax import model as model_lib


class Familiarity:
    """Scores views by their similarity to the run's training images (module docstring)."""

    def __init__(self, run, reference=None, progress: bool = False):
        self.run = run
        self._embed = jax.jit(lambda p, im: model_lib.image_embeddings(p, run.clip_config, im))
        self.reference = self._training_embeddings(progress) if reference is None else reference

    def _training_embeddings(self, progress: bool) -> np.ndarray:
        from slapjax.evaluators.records import Embeddings, Records
        from slapjax.selection import Selection

        records = Records.load(self.run.config.data.dir)
        rows = records.selected(Selection.from_config(self.run.config))
        rows &= ~np.asarray(records.meta["heldout"], bool)
        emb = Embeddings(records, progress=progress)
        return emb.images(self.run.params["clip"], self.run.clip_config, rows)[rows]

    def embed(self, images) -> np.ndarray:
        """[N, D] normalised E_V embeddings of uint8 images [N, S, S, 3]."""
        return np.asarray(self._embed(self.run.params["clip"], np.asarray(images, np.uint8)))

    def __call__(self, images) -> np.ndarray:
        """[N] the familiarity of each image (`fusion.familiarity`)."""
        return fusion.familiarity(self.embed(images), self.reference)
