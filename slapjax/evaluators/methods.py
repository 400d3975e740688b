"""The methods evaluation compares, each as `grid` (regions of every pair) and `phrasings`.

* `Slap`: a trained SLAP run (`slapjax.run.Run`); the E_V-frozen ablation is
  one too, loaded from its own folder. Its grounding score is minus the d_F
  from the predicted region to a point region at the viewer.
* `ClipNN`: the whole-scene baseline over the pretrained CLIP (`slapjax.baseline`),
  choosing among the still frames of the task's take. Its grounding score is the
  image-text cosine similarity.

Both read their embeddings through one shared `records.Embeddings`, so every
image is embedded once per distinct image tower.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from slapjax import baseline, regions
from slapjax.evaluators.common import viewer_distance
from slapjax.evaluators.records import Embeddings, EvalError, Records
from slapjax.run import Run, RunError


@dataclasses.dataclass
class Prediction:
    """Regions of the [N, T] pair grid in each image's ego frame (NaN where not predicted)."""

    mu: np.ndarray  # [N, T, 3]
    sigma: np.ndarray  # [N, T]
    score: np.ndarray | None = None  # [N, T] grounding score (higher = more likely here)
    # A mixture run's modes (model.modes = K > 1; None for K = 1), whose moments mu/sigma are:
    weights: np.ndarray | None = None  # [N, T, K]
    mode_mu: np.ndarray | None = None  # [N, T, K, 3]
    mode_sigma: np.ndarray | None = None  # [N, T, K]

    def modes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights [N, T, K], mu [N, T, K, 3], sigma [N, T, K]); K = 1 for a single region."""
        if self.weights is None:
            return np.ones(self.sigma.shape + (1,)), self.mu[:, :, None], self.sigma[..., None]
        return self.weights, self.mode_mu, self.mode_sigma


def d_f(pred: Prediction, records: Records) -> np.ndarray:
    """[N, T] d_F between predictions and the true (rectified) regions."""
    return regions.frechet_distance_np(
        pred.mu, pred.sigma, records.meta["target_mean"], records.meta["target_sigma"]
    )


def _pair_grid(records: Records, rows: np.ndarray):
    """(mask [N, T], record index, slot index, task index) of the real targets of `rows`."""
    mask = np.asarray(records.meta["task_mask"], bool) & np.asarray(rows, bool)[:, None]
    ri, ti = np.nonzero(mask)
    return mask, ri, ti, records.meta["task_index"][ri, ti]


def _fill(mask, ri, ti, values) -> np.ndarray:
    """[N, T, ...] float32 grid holding `values` [P, ...] at pairs (ri, ti), NaN elsewhere."""
    values = np.asarray(values)
    out = np.full((*mask.shape, *values.shape[1:]), np.nan, np.float32)
    out[ri, ti] = values
    return out


def _scatter(mask, ri, ti, mu_p, sigma_p):
    return _fill(mask, ri, ti, mu_p), _fill(mask, ri, ti, sigma_p)


class Slap:
    """A SLAP run folder as an evaluation method."""

    def __init__(self, run: Run):
        self.run = run

    @classmethod
    def load(cls, workdir: str) -> Slap:
        try:
            return cls(Run.from_workdir(workdir))
        except RunError as e:
            raise EvalError(str(e)) from e

    @property
    def modes(self) -> int:
        """K, the number of modes the run's head predicts (model.modes)."""
        return int(self.run.modes)

    def grid(self, emb: Embeddings, records: Records, rows: np.ndarray) -> Prediction:
        """Predictions for every real target of the records in `rows`, from task descriptions."""
        run = self.run
        e_img = emb.images(run.params["clip"], run.clip_config, rows)
        task_emb = emb.texts(
            run.params["clip"], run.clip_config, [t["description"] for t in records.tasks]
        )
        mask, ri, ti, tasks = _pair_grid(records, rows)
        # A mixture run's pairs are its moment-matched regions, what the other sections score.
        mu, sigma = _scatter(mask, ri, ti, *run.pairs(e_img[ri], task_emb[tasks]))
        if self.modes == 1:
            return Prediction(mu, sigma, -viewer_distance(mu, sigma))
        w, mode_mu, mode_sigma = (
            _fill(mask, ri, ti, a) for a in run.pairs_modes(e_img[ri], task_emb[tasks])
        )
        return Prediction(mu, sigma, -viewer_distance(mu, sigma), w, mode_mu, mode_sigma)

    def phrasings(self, emb: Embeddings, records: Records, ri, ti, strings):
        """Positions [P, R, 3] predicted for pairs (ri, ti) under each of R strings per pair."""
        run = self.run
        e_img = emb.images(run.params["clip"], run.clip_config, records.mask(ri))
        p, r = strings.shape
        flat = strings.ravel().tolist()
        present = [s for s in flat if s]
        e_txt = emb.texts(run.params["clip"], run.clip_config, present)
        e_txt = dict(zip(present, e_txt, strict=True))
        # Empty strings pad tasks with fewer phrasings; their predictions are never read.
        zero = np.zeros(run.clip_config.projection_dim, np.float32)
        e_l = np.stack([e_txt.get(s, zero) for s in flat])
        mu, _ = run.pairs(np.repeat(e_img[ri], r, axis=0), e_l)
        return mu.reshape(p, r, 3)


class ClipNN:
    """The CLIP-NN baseline over the pretrained CLIP (see slapjax.baseline)."""

    def __init__(self, path: str, dtype: str = "float32"):
        self.path = path
        self.clip_config, self.params = baseline.load_clip(path, dtype)

    def _best(self, emb: Embeddings, records: Records, strings, string_take):
        """World position of the best frame for each string within its take; similarity.

        Only still frames are candidates (a dataset prepared with --images all has moving ones
        too): the paper's scene images, so the baseline does not change with --images.
        """
        takes_needed = np.isin(records.meta["take_index"], np.unique(string_take)) & np.asarray(
            records.meta["still"], bool
        )
        e_img = emb.images(self.params, self.clip_config, takes_needed)
        rows = np.flatnonzero(takes_needed)
        e_txt = emb.texts(self.params, self.clip_config, list(strings))
        best, sim = baseline.best_frames(
            e_img[rows], records.meta["take_index"][rows], e_txt, np.asarray(string_take)
        )
        return records.meta["position"][rows[best]], rows[best], sim

    def task_regions(self, emb: Embeddings, records: Records) -> tuple[np.ndarray, np.ndarray]:
        """(world [M, 3], sigma [M]) of every task of the table: the viewer's position at the
        task's best frame of its take, and the take's mean sigma. Sets `best_rows`."""
        tasks = records.tasks
        take_of_task = np.array([t["take_index"] for t in tasks], np.int64)
        world, self.best_rows, _ = self._best(
            emb, records, [t["description"] for t in tasks], take_of_task
        )
        return world, baseline.take_sigmas(tasks, len(records.table["takes"]))[take_of_task]

    def grid(self, emb: Embeddings, records: Records, rows: np.ndarray) -> Prediction:
        tasks = records.tasks
        world, sig = self.task_regions(emb, records)
        mask, ri, ti, g = _pair_grid(records, rows)
        mu_p, sigma_p = baseline.predict_ego(
            world[g], sig[g], records.meta["position"][ri], records.meta["yaw"][ri]
        )
        mu, sigma = _scatter(mask, ri, ti, mu_p, sigma_p)
        # Grounding score: cosine similarity of this image with each task's text.
        e_img = emb.images(self.params, self.clip_config, rows)
        e_txt = emb.texts(self.params, self.clip_config, [t["description"] for t in tasks])
        score = np.full(mask.shape, np.nan, np.float32)
        score[ri, ti] = np.sum(e_img[ri] * e_txt[g], axis=-1)
        return Prediction(mu, sigma, score)

    def phrasings(self, emb: Embeddings, records: Records, ri, ti, strings):
        """World positions [P, R, 3] of the best frame of each string (NaN for empty strings)."""
        p, r = strings.shape
        take = records.meta["take_index"][ri]
        flat, flat_take = strings.ravel(), np.repeat(take, r)
        ok = flat != ""
        out = np.full((p * r, 3), np.nan)
        if ok.any():
            out[ok] = self._best(emb, records, flat[ok].tolist(), flat_take[ok])[0]
        return out.reshape(p, r, 3)
