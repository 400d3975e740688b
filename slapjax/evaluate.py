"""Evaluating a trained SLAP run: every measurement of the paper's Sec. IV-V.

    make eval EXP=synthetic
    python -m slapjax eval --exp synthetic [--workdir runs/synthetic] \
        [--frozen runs/synthetic_ev_frozen] [--finetune runs/synthetic_ft]

writes `report.md`, `report.json` and PNG plots into the run's workdir. The
run's own `config.json` says which data, kitchens and pretrained CLIP it used;
`--frozen` (default `<workdir>_ev_frozen`) is the E_V-frozen ablation run and
`--finetune` (default `<workdir>_ft`) a folder of per-scene fine-tuning runs
(any run below it whose `init_from` is set; its `data.takes` is the
demonstration and `model.train_vision` tells head-only from all).

Sets and rules (each also stated in the report):

* Test kitchens: the kitchens the run trained on (`data.kitchens`, minus
  `data.exclude_kitchens`). Pairs fall in the paper's three cells by the
  dataset's splits: unseen image (the take's held-out block) x unseen task,
  seen image x unseen task, unseen image x seen task.
* Affordance grounding: every held-out image of a test kitchen whose frame has
  an active task, in a take with at least three tasks. Three tasks of the take
  are drawn (the active one and two others, seeded by the record index, order
  shuffled). SLAP answers the task whose predicted region is nearest the
  viewer: the smallest d_F between the predicted region and a point region at
  the viewer (mu = 0 in the ego frame, sigma = 0), i.e. sqrt(|mu|^2 + 2 sigma^2).
  CLIP-NN answers the highest cosine similarity between the image's pretrained
  CLIP embedding and the task's text embedding. The same rule applied to the
  true regions is reported as the ceiling the rule allows.
* Task localization: d_F of every pair in a cell; the per-kitchen table is
  mean +- std over pairs; the paired t-test (scipy.stats.ttest_rel) is across
  the unseen tasks of the test kitchens, each task's d_F averaged over the
  held-out images of its take.
* Rephrasing stability: for every (held-out image, unseen task) pair, the
  task's description and rephrasings are predicted; the spread is the RMS
  horizontal distance of the predicted positions to their mean,
  sqrt(var_x + var_y); the table is its mean over pairs.
* Per-scene fine-tuning: for each demonstration take, its kitchen's pairs of
  (a) the demonstration's unseen tasks on all of its images (the paper's
  Table III: same activity, tasks not in the demonstration's training pairs)
  and (b) every task of the kitchen's other takes on their images (other
  activities of the same kitchen).

Metrics are pure functions over arrays (top of the file); the rest loads the
runs, computes every image embedding once per distinct image tower, and
writes the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time

import numpy as np
from scipy import stats

from slapjax import files

# =============================================================================
# Metrics: pure functions over arrays
# =============================================================================

CELLS = {
    # name: (image held out, task seen)
    "unseen_image_unseen_task": (True, False),
    "seen_image_unseen_task": (False, False),
    "unseen_image_seen_task": (True, True),
}
CELL_TITLES = {
    "unseen_image_unseen_task": "unseen image, unseen task",
    "seen_image_unseen_task": "seen image, unseen task",
    "unseen_image_seen_task": "unseen image, seen task",
}


def frechet(mu1, sigma1, mu2, sigma2) -> np.ndarray:
    """d_F between isotropic ground-plane Gaussians, in numpy; broadcasts."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    d2 = np.sum((mu1 - mu2) ** 2, axis=-1)
    d2 = d2 + 2.0 * (np.asarray(sigma1, np.float64) - np.asarray(sigma2, np.float64)) ** 2
    return np.sqrt(d2)


def viewer_distance(mu, sigma) -> np.ndarray:
    """d_F from a region (ego frame) to a point region at the viewer: sqrt(|mu|^2 + 2 sigma^2)."""
    mu = np.asarray(mu, np.float64)
    return frechet(mu, sigma, np.zeros_like(mu), 0.0)


def summary(values) -> dict:
    """mean, std (population), median and count of the finite values; NaN when none."""
    v = np.asarray(values, np.float64).ravel()
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
        "n": int(len(v)),
    }


def cell_masks(heldout, task_seen, task_mask, rows=None) -> dict[str, np.ndarray]:
    """[N, T] pair masks of the three cells; `rows` [N] bool restricts the images."""
    heldout = np.asarray(heldout, bool)[:, None]
    seen = np.asarray(task_seen, bool)
    base = np.asarray(task_mask, bool)
    if rows is not None:
        base = base & np.asarray(rows, bool)[:, None]
    return {
        name: base & (heldout == image_heldout) & (seen == task_is_seen)
        for name, (image_heldout, task_is_seen) in CELLS.items()
    }


def group_summaries(values, mask, groups) -> dict:
    """{group: summary of values[mask & group]}; `groups` is [N] (per image) or [N, T]."""
    values = np.asarray(values, np.float64)
    mask = np.asarray(mask, bool)
    groups = np.asarray(groups)
    if groups.ndim == 1:
        groups = np.broadcast_to(groups[:, None], mask.shape)
    out = {}
    for g in sorted(set(groups[mask].tolist())):
        out[g] = summary(values[mask & (groups == g)])
    return out


def per_task_means(values, mask, task_index) -> tuple[np.ndarray, np.ndarray]:
    """(task ids, mean of values over each task's pairs), tasks sorted, only tasks with pairs."""
    values = np.asarray(values, np.float64)
    mask = np.asarray(mask, bool)
    ids = np.asarray(task_index)[mask]
    v = values[mask]
    tasks = np.unique(ids)
    means = np.array([v[ids == t].mean() for t in tasks]) if len(tasks) else np.zeros(0)
    return tasks, means


def paired_test(a, b) -> dict:
    """Paired two-sided t-test of a against b (scipy.stats.ttest_rel): t > 0 when a > b."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired_test needs equal shapes, got {a.shape} and {b.shape}")
    n = int(a.size)
    out = {"n": n, "mean_a": float(np.mean(a)) if n else float("nan")}
    out["mean_b"] = float(np.mean(b)) if n else float("nan")
    if n < 2 or np.allclose(a, b):
        return {**out, "t": float("nan"), "dof": max(n - 1, 0), "p": float("nan")}
    res = stats.ttest_rel(a, b)
    return {**out, "t": float(res.statistic), "dof": int(n - 1), "p": float(res.pvalue)}


def draw_candidates(active_target, task_mask, rows, seed: int, k: int = 3):
    """Multiple-choice sets for grounding.

    For each row of `rows` (record indices) with an active target and at
    least k real targets: the active slot plus k-1 other slots drawn without
    replacement, in shuffled order. The draw for a record depends only on
    (seed, record), not on which other rows are evaluated.
    Returns (rows kept [n], candidate slots [n, k], position of the answer [n]).
    """
    active_target = np.asarray(active_target)
    task_mask = np.asarray(task_mask, bool)
    kept, cands, answers = [], [], []
    for r in np.asarray(rows, np.int64):
        a = int(active_target[r])
        others = [t for t in np.flatnonzero(task_mask[r]) if t != a]
        if a < 0 or not task_mask[r, a] or len(others) < k - 1:
            continue
        rng = np.random.default_rng([seed, int(r)])
        c = np.array([a, *rng.choice(others, size=k - 1, replace=False)], np.int64)
        c = c[rng.permutation(k)]
        kept.append(r)
        cands.append(c)
        answers.append(int(np.flatnonzero(c == a)[0]))
    if not kept:
        return np.zeros(0, np.int64), np.zeros((0, k), np.int64), np.zeros(0, np.int64)
    return np.asarray(kept), np.stack(cands), np.asarray(answers)


def choose(scores, lowest: bool) -> np.ndarray:
    """Index of the chosen candidate per row (first on ties)."""
    scores = np.asarray(scores, np.float64)
    return np.argmin(scores, axis=1) if lowest else np.argmax(scores, axis=1)


def accuracy_summary(correct, chance: float) -> dict:
    """Accuracy, a 95% Wilson interval and a binomial test against chance (greater)."""
    correct = np.asarray(correct, bool)
    n, hits = int(correct.size), int(correct.sum())
    if not n:
        nan = float("nan")
        return {"accuracy": nan, "n": 0, "correct": 0, "ci95": [nan, nan], "p_vs_chance": nan}
    ci = stats.binomtest(hits, n).proportion_ci(0.95, method="wilson")
    p = stats.binomtest(hits, n, chance, alternative="greater").pvalue
    return {
        "accuracy": hits / n,
        "n": n,
        "correct": hits,
        "ci95": [float(ci.low), float(ci.high)],
        "p_vs_chance": float(p),
    }


def phrase_spread(positions, valid) -> np.ndarray:
    """[P] horizontal spread of P sets of predicted positions [P, R, 3] over phrasings.

    sqrt(var_x + var_y) over the valid phrasings of each set (population
    variance), i.e. the RMS horizontal distance to their mean; NaN for sets
    with fewer than two phrasings.
    """
    p = np.asarray(positions, np.float64)[..., :2]
    w = np.asarray(valid, bool)
    n = w.sum(axis=1)
    safe = np.maximum(n, 1)[:, None]
    mean = np.where(w[..., None], p, 0.0).sum(axis=1) / safe
    d2 = np.where(w, np.sum((p - mean[:, None]) ** 2, axis=-1), 0.0).sum(axis=1)
    return np.where(n >= 2, np.sqrt(d2 / np.maximum(n, 1)), np.nan)


def fmt_stat(s: dict | None, digits: int = 2) -> str:
    """'0.36 ± 0.30' for a summary (— when empty)."""
    if not s or not s.get("n"):
        return "—"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


FT_METHODS = (
    ("clip_nn", "CLIP-NN"),
    ("base", "SLAP (base)"),
    ("head", "SLAP (FT A)"),
    ("all", "SLAP (FT all)"),
)


def finetune_table(results: dict, test_set: str = "demo_unseen") -> str:
    """Table III as markdown from {take: {"kitchen", test_set: {method: summary}}}.

    One column per demonstration (kitchen, take), one row per method of
    FT_METHODS present in any column; the best mean of a column in bold.
    """
    takes = [t for t in results if test_set in results[t]]
    header = [""] + [
        "all demos d_F ↓" if t == POOLED else f"{results[t]['kitchen']} ({t}) d_F ↓" for t in takes
    ]
    best = {}
    for t in takes:
        means = {m: s["mean"] for m, s in results[t][test_set].items() if s and s.get("n")}
        best[t] = min(means, key=means.get) if means else None
    rows = []
    for key, label in FT_METHODS:
        if not any(key in results[t][test_set] for t in takes):
            continue
        row = [label]
        for t in takes:
            cell = fmt_stat(results[t][test_set].get(key))
            row.append(f"**{cell}**" if best[t] == key else cell)
        rows.append(row)
    return markdown_table(header, rows)


# =============================================================================
# Data: the records, their tasks, and image/text embeddings computed once
# =============================================================================


class EvalError(RuntimeError):
    """The evaluation cannot run (missing run, data, or pretrained CLIP)."""


@dataclasses.dataclass
class Records:
    """Every record of the dataset (record order) with its metadata columns."""

    data_dir: str
    meta: dict  # columns from input_pipeline.example_metadata
    table: dict  # tasks.json

    @classmethod
    def load(cls, data_dir: str) -> Records:
        from slapjax import input_pipeline

        if not os.path.exists(data_dir):
            raise EvalError(f"data dir {data_dir!r} (config.data.dir of the run) does not exist")
        meta = dict(input_pipeline.example_metadata(data_dir))
        table = input_pipeline.load_task_table(data_dir)
        return cls(data_dir, meta, table)

    @property
    def n(self) -> int:
        return len(self.meta["kitchen"])

    @property
    def tasks(self) -> list[dict]:
        return self.table["tasks"]

    def rows(self, *, kitchens=None, exclude_kitchens=(), takes=None) -> np.ndarray:
        """[N] bool: records of `kitchens` (None: all), not excluded, of `takes` (None: all)."""
        keep = np.ones(self.n, bool)
        if kitchens:
            keep &= np.isin(self.meta["kitchen"], list(kitchens))
        if exclude_kitchens:
            keep &= ~np.isin(self.meta["kitchen"], list(exclude_kitchens))
        if takes:
            keep &= np.isin(self.meta["take_name"], list(takes))
        return keep


def _csv(text) -> list[str]:
    return [s.strip() for s in str(text or "").split(",") if s.strip()]


def _fingerprint(tree, keys, extra="") -> str:
    """Hash of the leaves under `keys` of a parameter dict (identical towers share embeddings)."""
    import jax

    h = hashlib.sha1(extra.encode())
    for key in keys:
        leaves = jax.tree_util.tree_leaves_with_path(tree.get(key, {}))
        for path, leaf in leaves:
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(jax.tree_util.keystr(path).encode())
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.tobytes())
    return h.hexdigest()


class Embeddings:
    """Image embeddings per distinct image tower and text embeddings per text tower."""

    def __init__(self, records: Records, batch_size: int = 64, progress: bool = True):
        self.records, self.batch_size, self.progress = records, batch_size, progress
        self._images: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._texts: dict[str, dict[str, np.ndarray]] = {}
        self._fns: dict[str, object] = {}

    def images(self, clip_params, clip_config, rows: np.ndarray) -> np.ndarray:
        """[N, D] normalised E_V embeddings, filled (at least) for the records in `rows`."""
        import jax

        from slapjax import input_pipeline
        from slapjax import model as model_lib

        key = _fingerprint(
            clip_params, ("vision_model", "visual_projection"), repr(clip_config.vision)
        )
        n = self.records.n
        if key not in self._images:
            self._images[key] = (
                np.zeros((n, clip_config.projection_dim), np.float32),
                np.zeros(n, bool),
            )
        emb, done = self._images[key]
        todo = np.asarray(rows, bool) & ~done
        if not todo.any():
            return emb
        fn_key = repr(clip_config)
        if fn_key not in self._fns:
            self._fns[fn_key] = jax.jit(
                lambda p, im: model_lib.image_embeddings(p, clip_config, im)
            )
        fn = self._fns[fn_key]
        kitchens = sorted(set(self.records.meta["kitchen"][todo].tolist()))
        wanted = set(np.flatnonzero(todo).tolist())
        loader = input_pipeline.make_eval_loader(
            self.records.data_dir,
            batch_size=self.batch_size,
            kitchens=kitchens,
            process_index=0,
            process_count=1,
        )
        from tqdm import tqdm

        total = int(np.ceil(self.records.rows(kitchens=kitchens).sum() / self.batch_size))
        for batch in tqdm(
            loader,
            total=total,
            desc=f"image embeddings ({key[:8]})",
            disable=not self.progress,
            dynamic_ncols=True,
        ):
            idx = np.asarray(batch["example_index"])
            ok = np.asarray(batch["valid"], bool) & np.isin(idx, list(wanted))
            if not ok.any():
                continue
            out = np.asarray(fn(clip_params, np.asarray(batch["image"])))
            emb[idx[ok]] = out[ok]
            done[idx[ok]] = True
        return emb

    def texts(self, clip_params, clip_config, strings: list[str]) -> np.ndarray:
        """[len(strings), D] normalised E_L embeddings, each distinct string embedded once."""
        from slapjax import text_cache

        key = _fingerprint(clip_params, ("text_model", "text_projection"), repr(clip_config.text))
        cache = self._texts.setdefault(key, {})
        missing = list(dict.fromkeys(s for s in strings if s not in cache))
        if missing:
            emb = text_cache.embed_strings(clip_params, clip_config, missing, progress=False)
            cache.update(zip(missing, emb, strict=True))
        if not strings:
            return np.zeros((0, clip_config.projection_dim), np.float32)
        return np.stack([cache[s] for s in strings]).astype(np.float32)


# =============================================================================
# Methods: a trained SLAP run, and CLIP-NN
# =============================================================================


@dataclasses.dataclass
class Prediction:
    """Regions of the [N, T] pair grid in each image's ego frame (NaN where not predicted)."""

    mu: np.ndarray  # [N, T, 3]
    sigma: np.ndarray  # [N, T]
    score: np.ndarray | None = None  # [N, T] grounding score (higher = more likely here)


class Run:
    """A SLAP run folder: its config, CLIP config, parameters and head."""

    PAIR_CHUNK = 2048

    def __init__(self, workdir: str):
        from slapjax import model as model_lib
        from slapjax import train

        self.workdir = os.path.abspath(workdir)
        try:
            self.config, self.clip_config, self.params = train.load_params(self.workdir)
        except train.TrainingError as e:
            raise EvalError(str(e)) from e
        self.head = model_lib.head_from_config(self.config)
        self._apply = None

    def pairs(self, e_v, e_l) -> tuple[np.ndarray, np.ndarray]:
        """Head on P (image embedding [P, D], text embedding [P, D]) pairs -> mu [P, 3], sigma [P]."""
        import jax

        if self._apply is None:
            self._apply = jax.jit(lambda p, v, t: self.head.apply({"params": p}, v, t[:, None, :]))
        p = len(e_v)
        mus, sigmas = [], []
        for start in range(0, p, self.PAIR_CHUNK):
            v = e_v[start : start + self.PAIR_CHUNK]
            t = e_l[start : start + self.PAIR_CHUNK]
            pad = self.PAIR_CHUNK - len(v)
            # Padded to one chunk size so the head compiles once.
            v = np.pad(v, ((0, pad), (0, 0)))
            t = np.pad(t, ((0, pad), (0, 0)))
            mu, sigma = self._apply(self.params["head"], v, t)
            mus.append(np.asarray(mu)[: len(v) - pad, 0])
            sigmas.append(np.asarray(sigma)[: len(v) - pad, 0])
        if not mus:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        return np.concatenate(mus), np.concatenate(sigmas)

    def grid(self, emb: Embeddings, records: Records, rows: np.ndarray) -> Prediction:
        """Predictions for every real target of the records in `rows`, from task descriptions."""
        e_img = emb.images(self.params["clip"], self.clip_config, rows)
        task_emb = emb.texts(
            self.params["clip"], self.clip_config, [t["description"] for t in records.tasks]
        )
        mask = np.asarray(records.meta["task_mask"], bool) & np.asarray(rows, bool)[:, None]
        ri, ti = np.nonzero(mask)
        tasks = records.meta["task_index"][ri, ti]
        mu_p, sigma_p = self.pairs(e_img[ri], task_emb[tasks])
        n, t = mask.shape
        mu = np.full((n, t, 3), np.nan, np.float32)
        sigma = np.full((n, t), np.nan, np.float32)
        mu[ri, ti], sigma[ri, ti] = mu_p, sigma_p
        return Prediction(mu, sigma, -viewer_distance(mu, sigma))

    def phrasings(self, emb: Embeddings, records: Records, ri, ti, strings):
        """Positions [P, R, 3] predicted for pairs (ri, ti) under each of R strings per pair."""
        e_img = emb.images(self.params["clip"], self.clip_config, _rows_mask(records, ri))
        p, r = strings.shape
        flat = [s for s in strings.ravel().tolist()]
        present = [s for s in flat if s]
        e_txt = emb.texts(self.params["clip"], self.clip_config, present)
        e_txt = dict(zip(present, e_txt, strict=True))
        zero = np.zeros(self.clip_config.projection_dim, np.float32)
        e_l = np.stack([e_txt.get(s, zero) for s in flat])
        mu, _ = self.pairs(np.repeat(e_img[ri], r, axis=0), e_l)
        return mu.reshape(p, r, 3)


def _rows_mask(records: Records, rows) -> np.ndarray:
    m = np.zeros(records.n, bool)
    m[np.asarray(rows, np.int64)] = True
    return m


class ClipNN:
    """The CLIP-NN baseline over the pretrained CLIP (see slapjax.baseline)."""

    def __init__(self, path: str, dtype: str = "float32"):
        from slapjax import baseline

        self.path = path
        self.clip_config, self.params = baseline.load_clip(path, dtype)

    def _best(self, emb: Embeddings, records: Records, strings, string_take):
        """World position of the best frame for each string within its take; similarity."""
        from slapjax import baseline

        takes_needed = np.isin(records.meta["take_index"], np.unique(string_take))
        e_img = emb.images(self.params, self.clip_config, takes_needed)
        rows = np.flatnonzero(takes_needed)
        e_txt = emb.texts(self.params, self.clip_config, list(strings))
        best, sim = baseline.best_frames(
            e_img[rows], records.meta["take_index"][rows], e_txt, np.asarray(string_take)
        )
        return records.meta["position"][rows[best]], rows[best], sim

    def grid(self, emb: Embeddings, records: Records, rows: np.ndarray) -> Prediction:
        from slapjax import baseline

        tasks = records.tasks
        take_of_task = np.array([t["take_index"] for t in tasks], np.int64)
        world, self.best_rows, _ = self._best(
            emb, records, [t["description"] for t in tasks], take_of_task
        )
        sig = baseline.take_sigmas(tasks, len(records.table["takes"]))[take_of_task]
        mask = np.asarray(records.meta["task_mask"], bool) & np.asarray(rows, bool)[:, None]
        ri, ti = np.nonzero(mask)
        g = records.meta["task_index"][ri, ti]
        mu_p, sigma_p = baseline.predict_ego(
            world[g], sig[g], records.meta["position"][ri], records.meta["yaw"][ri]
        )
        n, t = mask.shape
        mu = np.full((n, t, 3), np.nan, np.float32)
        sigma = np.full((n, t), np.nan, np.float32)
        mu[ri, ti], sigma[ri, ti] = mu_p, sigma_p
        # Grounding score: cosine similarity of this image with each task's text.
        e_img = emb.images(self.params, self.clip_config, rows)
        e_txt = emb.texts(self.params, self.clip_config, [t["description"] for t in tasks])
        score = np.full((n, t), np.nan, np.float32)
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


def d_f(pred: Prediction, records: Records) -> np.ndarray:
    """[N, T] d_F between predictions and the true (rectified) regions."""
    return frechet(pred.mu, pred.sigma, records.meta["target_mean"], records.meta["target_sigma"])


# =============================================================================
# The report's sections
# =============================================================================

METHOD_LABELS = {
    "clip_nn": "CLIP-NN",
    "slap_ev_frozen": "SLAP (E_V frozen)",
    "slap": "SLAP",
    "base": "SLAP (base)",
    "head": "SLAP (FT A)",
    "all": "SLAP (FT all)",
}
METHOD_COLOURS = {
    "clip_nn": "tab:orange",
    "slap_ev_frozen": "tab:green",
    "slap": "tab:blue",
    "truth": "0.6",
    "base": "tab:purple",
    "head": "tab:cyan",
    "all": "tab:blue",
}


def grounding_section(records: Records, preds: dict, test_rows, seed: int) -> dict:
    rows = np.flatnonzero(test_rows & records.meta["heldout"])
    kept, cand, answer = draw_candidates(
        records.meta["active_target"], records.meta["task_mask"], rows, seed
    )
    chance = 1.0 / cand.shape[1]
    out = {"chance": chance, "images": int(len(kept)), "methods": {}}
    truth = -viewer_distance(records.meta["target_mean"], records.meta["target_sigma"])
    scored = {**{k: p.score for k, p in preds.items()}, "truth": truth}
    seen_active = records.meta["task_seen"][kept, records.meta["active_target"][kept]]
    for name, score in scored.items():
        s = score[kept[:, None], cand]
        correct = choose(s, lowest=False) == answer
        res = accuracy_summary(correct, chance)
        res["active_seen"] = accuracy_summary(correct[seen_active], chance)
        res["active_unseen"] = accuracy_summary(correct[~seen_active], chance)
        out["methods"][name] = res
    return out


def localization_section(records: Records, preds: dict, test_rows) -> dict:
    masks = cell_masks(
        records.meta["heldout"], records.meta["task_seen"], records.meta["task_mask"], test_rows
    )
    errors = {k: d_f(p, records) for k, p in preds.items()}
    out = {"cells": {}, "per_kitchen": {}, "tests": {}, "per_task": {}}
    for cell, m in masks.items():
        out["cells"][cell] = {k: summary(e[m]) for k, e in errors.items()}
    main = masks["unseen_image_unseen_task"]
    for k, e in errors.items():
        for kitchen, s in group_summaries(e, main, records.meta["kitchen"]).items():
            out["per_kitchen"].setdefault(kitchen, {})[k] = s
    per_task = {k: per_task_means(e, main, records.meta["task_index"]) for k, e in errors.items()}
    out["per_task"] = {
        k: {"tasks": t.tolist(), "d_F": m.tolist()} for k, (t, m) in per_task.items()
    }
    pairs = [("clip_nn", "slap"), ("clip_nn", "slap_ev_frozen"), ("slap_ev_frozen", "slap")]
    for a, b in pairs:
        if a in per_task and b in per_task:
            out["tests"][f"{a}_vs_{b}"] = paired_test(per_task[a][1], per_task[b][1])
    return out, errors, masks


def rephrasing_section(records: Records, methods: dict, emb: Embeddings, test_rows) -> dict:
    mask = cell_masks(
        records.meta["heldout"], records.meta["task_seen"], records.meta["task_mask"], test_rows
    )["unseen_image_unseen_task"]
    ri, ti = np.nonzero(mask)
    g = records.meta["task_index"][ri, ti]
    phrasings = [[t["description"], *t.get("rephrasings", [])] for t in records.tasks]
    width = max((len(p) for p in phrasings), default=1)
    table = np.array([p + [""] * (width - len(p)) for p in phrasings], dtype=object)
    strings = table[g] if len(g) else np.zeros((0, width), object)
    valid = strings != ""
    out = {"pairs": int(len(ri)), "phrasings_per_task": float(valid.sum(1).mean()) if len(g) else 0}
    out["methods"] = {}
    for name, method in methods.items():
        if not len(ri) or width < 2:
            out["methods"][name] = summary([])
            continue
        pos = method.phrasings(emb, records, ri, ti, strings.astype(str))
        out["methods"][name] = summary(phrase_spread(pos, valid))
    return out


def finetune_runs(folder: str) -> list[dict]:
    """Fine-tuning runs below `folder`: [{workdir, take, kind}] (kind 'head' or 'all')."""
    found = []
    for dirpath, dirnames, filenames in os.walk(folder):
        if "config.json" not in filenames:
            continue
        dirnames[:] = []  # a run folder's own subfolders are checkpoints, not runs
        with open(os.path.join(dirpath, "config.json")) as f:
            config = json.load(f)
        takes = _csv(config.get("data", {}).get("takes", ""))
        if not config.get("init_from") or len(takes) != 1:
            continue
        if not os.path.isdir(os.path.join(dirpath, "checkpoints")):
            continue
        kind = "all" if config.get("model", {}).get("train_vision", False) else "head"
        found.append({"workdir": dirpath, "take": takes[0], "kind": kind})
    return sorted(found, key=lambda r: (r["take"], r["kind"]))


POOLED = "pooled"


def finetune_section(records, base: Run, clip_nn, emb, runs: list[dict], excluded) -> dict:
    """{take: results of its demo, ..., "pooled": all demos' pairs} (see the module docstring)."""
    out, pooled = {}, {}
    take_kitchen = {t["take_name"]: t["kitchen"] for t in records.table["takes"]}
    by_take: dict[str, dict] = {}
    for r in runs:
        by_take.setdefault(r["take"], {})[r["kind"]] = r["workdir"]
    for take, kinds in by_take.items():
        if take not in take_kitchen:
            print(f"[eval] skipping fine-tuning runs of unknown take {take!r}", file=sys.stderr)
            continue
        kitchen = take_kitchen[take]
        in_kitchen = records.rows(kitchens=[kitchen])
        demo = records.rows(takes=[take])
        others = in_kitchen & ~demo
        mask = np.asarray(records.meta["task_mask"], bool)
        sets = {"demo_unseen": mask & demo[:, None] & ~records.meta["task_seen"]}
        if others.any():
            sets["other_takes"] = mask & others[:, None]
        methods = {"base": base}
        for kind, wd in kinds.items():
            methods[kind] = Run(wd)
        if clip_nn is not None:
            methods["clip_nn"] = clip_nn
        res = {
            "kitchen": kitchen,
            "held_out_of_base": kitchen in excluded,
            "runs": kinds,
            "demo_images": int(demo.sum()),
            "other_take_images": int(others.sum()),
        }
        for name, method in methods.items():
            e = d_f(method.grid(emb, records, in_kitchen), records)
            for set_name, m in sets.items():
                res.setdefault(set_name, {})[name] = summary(e[m])
                pooled.setdefault(set_name, {}).setdefault(name, []).append(e[m])
        out[take] = res
    if len(out) > 1:
        # Every demonstration's pairs together (each demo is its own fine-tuning).
        out[POOLED] = {"kitchen": "all demos", "held_out_of_base": True, "runs": {}}
        for set_name, per in pooled.items():
            out[POOLED][set_name] = {k: summary(np.concatenate(v)) for k, v in per.items()}
    return out


# =============================================================================
# Plots
# =============================================================================


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> None:
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    _plt().close(fig)


def plot_grounding(grounding: dict, path: str) -> None:
    plt = _plt()
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap", "truth") if k in grounding["methods"]]
    labels = [METHOD_LABELS.get(k, "true regions\n(rule's ceiling)") for k in names]
    acc = [grounding["methods"][k]["accuracy"] * 100 for k in names]
    lo = [a - grounding["methods"][k]["ci95"][0] * 100 for a, k in zip(acc, names, strict=True)]
    hi = [grounding["methods"][k]["ci95"][1] * 100 - a for a, k in zip(acc, names, strict=True)]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    bars = ax.bar(labels, acc, yerr=[lo, hi], capsize=4, color=[METHOD_COLOURS[k] for k in names])
    if "truth" in names:
        bars[-1].set_hatch("//")
        bars[-1].set_alpha(0.6)
    ax.axhline(grounding["chance"] * 100, ls="--", color="k", lw=1, label="chance (1/3)")
    for b, a, h in zip(bars, acc, hi, strict=True):
        ax.text(b.get_x() + b.get_width() / 2, a + h + 1, f"{a:.0f}%", ha="center", va="bottom")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 118)
    ax.set_title(f"Affordance grounding: 1 of 3 tasks, {grounding['images']} held-out images")
    ax.legend(loc="upper right", frameon=False, fontsize=8)
    _save(fig, path)


def plot_localization(errors: dict, masks: dict, path: str) -> None:
    plt = _plt()
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in errors]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(names)
    for j, name in enumerate(names):
        data = [errors[name][m][np.isfinite(errors[name][m])] for m in masks.values()]
        pos = np.arange(len(masks)) + (j - (len(names) - 1) / 2) * width
        bp = ax.boxplot(
            [d if len(d) else [np.nan] for d in data],
            positions=pos,
            widths=width * 0.85,
            patch_artist=True,
            showfliers=True,
            flierprops={"markersize": 2, "alpha": 0.4},
            medianprops={"color": "k"},
        )
        for box in bp["boxes"]:
            box.set_facecolor(METHOD_COLOURS[name])
        ax.plot([], [], "s", color=METHOD_COLOURS[name], label=METHOD_LABELS[name])
    ax.set_xticks(np.arange(len(masks)))
    ax.set_xticklabels([CELL_TITLES[c].replace(", ", "\n") for c in masks])
    ax.axvline(0.5, ls="--", color="0.5", lw=1)
    ax.set_ylabel("Fréchet distance d_F (m)")
    ax.set_title("Task localization error per image-task pair")
    ax.legend(frameon=False)
    _save(fig, path)


def plot_finetune(ft: dict, path: str) -> None:
    plt = _plt()
    takes = list(ft)
    keys = [k for k, _ in FT_METHODS if any(k in ft[t]["demo_unseen"] for t in takes)]
    fig, ax = plt.subplots(figsize=(2.2 + 1.8 * len(takes), 3.8))
    width = 0.8 / max(len(keys), 1)
    for j, key in enumerate(keys):
        means = [ft[t]["demo_unseen"].get(key, {}).get("mean", np.nan) for t in takes]
        stds = [ft[t]["demo_unseen"].get(key, {}).get("std", np.nan) for t in takes]
        x = np.arange(len(takes)) + (j - (len(keys) - 1) / 2) * width
        ax.bar(
            x,
            means,
            width,
            yerr=stds,
            capsize=3,
            label=dict(FT_METHODS)[key],
            color=METHOD_COLOURS.get(key if key != "clip_nn" else "clip_nn"),
        )
    ax.set_xticks(np.arange(len(takes)))
    ax.set_xticklabels(
        ["all demos\n(pooled)" if t == POOLED else f"{ft[t]['kitchen']}\n(demo {t})" for t in takes]
    )
    ax.set_ylabel("d_F on the demo's unseen tasks (m)")
    ax.set_title("Per-scene fine-tuning on one demonstration")
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path)


def load_ground_truth(path: str | None) -> dict | None:
    if not path or not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def plot_map(path: str, title: str, kitchen_gt, trajectory, panels: list[dict]) -> None:
    """Top-down map: stations (if known), the take's path, and per panel one camera with regions.

    panels: [{"origin", "yaw", "thumb" (uint8 image or None), "tasks": [{"label",
    "truth": (mu_world, sigma), "pred": {method: (mu_world, sigma)}}]}].
    """
    from matplotlib.patches import Circle, Rectangle

    plt = _plt()
    fig, axes = plt.subplots(
        2,
        len(panels),
        figsize=(5.2 * len(panels), 6.4),
        squeeze=False,
        gridspec_kw={"height_ratios": [1, 2.6], "hspace": 0.08},
    )
    for thumb_ax, panel in zip(axes[0], panels, strict=True):
        # The query image itself, above its map.
        thumb_ax.axis("off")
        if panel.get("thumb") is not None:
            thumb_ax.imshow(panel["thumb"])
        thumb_ax.set_title(panel.get("title", ""), fontsize=9)
    task_colours = plt.get_cmap("tab10")
    styles = {"truth": "-", "slap": "--", "clip_nn": ":", "base": "-.", "head": ":", "all": "--"}
    for ax, panel in zip(axes[1], panels, strict=True):
        if kitchen_gt is not None:
            lx, ly = kitchen_gt["room"]["size"][:2]
            ax.add_patch(Rectangle((0, 0), lx, ly, fill=False, lw=1.5, color="k"))
            for name, st in kitchen_gt.get("stations", {}).items():
                lo, hi = st["footprint"]["lo"], st["footprint"]["hi"]
                ax.add_patch(
                    Rectangle(
                        lo,
                        hi[0] - lo[0],
                        hi[1] - lo[1],
                        color=st.get("rgb", "0.7"),
                        alpha=0.55,
                        lw=0,
                    )
                )
                ax.text(
                    (lo[0] + hi[0]) / 2,
                    (lo[1] + hi[1]) / 2,
                    name,
                    ha="center",
                    va="center",
                    fontsize=7,
                )
        ax.plot(trajectory[:, 0], trajectory[:, 1], ".", color="0.75", ms=2, zorder=1)
        o, yaw = np.asarray(panel["origin"]), float(panel["yaw"])
        ax.plot(o[0], o[1], "k^", ms=8, zorder=5)
        ax.arrow(o[0], o[1], 0.5 * np.cos(yaw), 0.5 * np.sin(yaw), width=0.02, color="k", zorder=5)
        for j, task in enumerate(panel["tasks"]):
            c = task_colours(j % 10)
            for method, (mu, sigma) in [("truth", task["truth"]), *task["pred"].items()]:
                if not np.all(np.isfinite(mu)):
                    continue
                ax.add_patch(
                    Circle(
                        mu[:2],
                        max(float(sigma), 0.03),
                        fill=False,
                        color=c,
                        ls=styles.get(method, "-"),
                        lw=1.8,
                    )
                )
                marker = {"truth": "o", "slap": "x", "clip_nn": "+"}.get(method, "x")
                ax.plot(mu[0], mu[1], marker, color=c, ms=6)
                if method != "truth":
                    # The error itself: true centre to predicted centre.
                    t_mu = task["truth"][0]
                    ax.plot(
                        [t_mu[0], mu[0]],
                        [t_mu[1], mu[1]],
                        styles.get(method, "-"),
                        color=c,
                        lw=0.8,
                        alpha=0.7,
                    )
            ax.plot([], [], "-", color=c, label=task["label"][:56])
        for method in ["truth", *panel["tasks"][0]["pred"]] if panel["tasks"] else []:
            name = "true region" if method == "truth" else METHOD_LABELS.get(method, method)
            ax.plot([], [], styles.get(method, "-"), color="k", label=name)
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_xlabel("x (m, world)")
        ax.set_ylabel("y (m, world)")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    fig.suptitle(title, fontsize=11)
    _save(fig, path)


def map_panels(
    records: Records, preds: dict, take: str, rows, slots, thumbs, demo: bool = False
) -> list[dict]:
    """Panels for `plot_map`: the given records (cameras) and target slots (tasks).

    `demo`: the take is a fine-tuning demonstration, trained on every image.
    """
    from slapjax import geometry

    panels = []
    for r, thumb in zip(rows, thumbs, strict=True):
        o, yaw = records.meta["position"][r], records.meta["yaw"][r]
        tasks = []
        for t in slots:
            g = int(records.meta["task_index"][r, t])
            task = records.tasks[g]
            truth = (np.asarray(task["mean"]), task["sigma"])
            pred = {}
            for name, p in preds.items():
                mu = p.mu[r, t]
                pred[name] = (geometry.ego_to_world(mu, o, yaw), p.sigma[r, t])
            split = "seen" if task["seen"] else "unseen"
            tasks.append(
                {"label": f"[{split}] {task['description']}", "truth": truth, "pred": pred}
            )
        frame = int(records.meta["frame_index"][r])
        held = "held-out" if records.meta["heldout"][r] else "seen"
        held = "demo" if demo else held
        panels.append(
            {
                "origin": o,
                "yaw": yaw,
                "thumb": thumb,
                "tasks": tasks,
                "title": f"{take} frame {frame} ({held} image)",
            }
        )
    return panels


def _spread_out(positions, first: int, k: int, chosen=()) -> list[int]:
    """Greedy farthest-point choice of k indices into positions, starting from `first`."""
    chosen = list(chosen) or [first]
    while len(chosen) < min(k, len(positions)):
        d = np.min(
            np.linalg.norm(positions[:, None, :2] - positions[chosen][None, :, :2], axis=-1), 1
        )
        chosen.append(int(np.argmax(d)))
    return chosen


def pick_map_examples(records: Records, take: str, k: int = 3, min_apart: float = 0.5):
    """Up to k images of `take` and up to 3 of its tasks (unseen first) for the map.

    Held-out images first, chosen far apart; a held-out block often stands at
    one station, so when they are within `min_apart` metres of each other the
    other panels come from the rest of the take, again far apart.
    """
    take_rows = np.flatnonzero(records.rows(takes=[take]))
    take_rows = take_rows[np.argsort(records.meta["frame_index"][take_rows])]
    pos = records.meta["position"][take_rows]
    held = np.flatnonzero(records.meta["heldout"][take_rows])
    start = int(held[0]) if len(held) else 0
    if len(held):
        picked = [int(held[i]) for i in _spread_out(pos[held], 0, k)]
        spread = np.linalg.norm(pos[picked][:, None, :2] - pos[picked][None, :, :2], axis=-1)
        if spread.max() < min_apart:
            picked = picked[:1]
    else:
        picked = [start]
    picked = _spread_out(pos, picked[0], k, chosen=picked)
    rows = take_rows[picked]
    r0 = rows[0]
    real = np.flatnonzero(records.meta["task_mask"][r0])
    seen = records.meta["task_seen"][r0, real]
    slots = [*real[~seen], *real[seen]][:3]
    return rows, slots


def thumbnails(records: Records, rows) -> list:
    from slapjax import input_pipeline

    source = input_pipeline.data_source(records.data_dir)
    return [np.asarray(source[int(r)]["image"]) for r in rows]


# =============================================================================
# evaluate(): all sections, report.md / report.json / plots
# =============================================================================


def _default_ground_truth(config) -> str | None:
    candidates = []
    if "synthetic" in config:
        candidates.append(os.path.join(config.synthetic.root, "egoexo"))
    data_dir = config.data.dir.rstrip("/")
    candidates += [os.path.join(os.path.dirname(data_dir), "egoexo"), config.data.egoexo_root]
    for c in candidates:
        if c and os.path.exists(os.path.join(c, "synth_ground_truth.json")):
            return os.path.join(c, "synth_ground_truth.json")
    return None


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def evaluate(
    workdir: str,
    *,
    frozen: str | None = None,
    finetune: str | None = None,
    clip: str | None = None,
    ground_truth: str | None = None,
    data_dir: str | None = None,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = True,
) -> dict:
    """Evaluates the run in `workdir`; writes report.md, report.json and plots there.

    `frozen`: the E_V-frozen run; `finetune`: a folder of fine-tuning runs;
    `clip`: the pretrained CLIP for CLIP-NN (default: the run's clip.init);
    `ground_truth`: synth_ground_truth.json for maps (default: found next to
    the synthetic data, if any); `data_dir`: overrides the run's data.dir.
    Returns the report dict (what report.json holds).
    """
    t0 = time.time()

    def say(msg):
        if progress:
            print(f"[eval {time.time() - t0:5.0f}s] {msg}", flush=True)

    workdir = os.path.abspath(workdir)
    run = Run(workdir)
    config = run.config
    data_dir = data_dir or config.data.dir
    records = Records.load(data_dir)
    emb = Embeddings(records, batch_size=batch_size, progress=progress)
    exclude = _csv(config.data.exclude_kitchens)
    test_rows = records.rows(
        kitchens=_csv(config.data.kitchens), exclude_kitchens=exclude, takes=_csv(config.data.takes)
    )
    if not test_rows.any():
        raise EvalError(f"{workdir}: no records of the kitchens the run trained on in {data_dir}")
    report = {
        "run": workdir,
        "data_dir": os.path.abspath(data_dir),
        "test_kitchens": sorted(set(records.meta["kitchen"][test_rows].tolist())),
        "excluded_kitchens": exclude,
        "seed": seed,
    }

    say(f"SLAP ({workdir}) on {int(test_rows.sum())} images")
    methods = {"slap": run}
    preds = {"slap": run.grid(emb, records, test_rows)}
    if frozen:
        say(f"SLAP E_V frozen ({frozen})")
        methods["slap_ev_frozen"] = Run(frozen)
        preds["slap_ev_frozen"] = methods["slap_ev_frozen"].grid(emb, records, test_rows)
        report["frozen_run"] = os.path.abspath(frozen)
    clip_path = clip or config.clip.init
    say(f"CLIP-NN with the pretrained CLIP {clip_path!r}")
    try:
        clip_nn = ClipNN(clip_path, config.model.dtype)
    except Exception as e:  # noqa: BLE001 -- named in the error raised
        raise EvalError(f"CLIP-NN: {e}") from e
    methods["clip_nn"] = clip_nn
    preds["clip_nn"] = clip_nn.grid(emb, records, test_rows)
    report["clip"] = clip_path

    say("affordance grounding")
    report["grounding"] = grounding_section(records, preds, test_rows, seed)
    say("task localization")
    report["localization"], errors, masks = localization_section(records, preds, test_rows)
    say("rephrasing stability")
    report["rephrasing"] = rephrasing_section(records, methods, emb, test_rows)

    ft_runs = finetune_runs(finetune) if finetune and os.path.isdir(finetune) else []
    if ft_runs:
        say(f"per-scene fine-tuning ({len(ft_runs)} runs under {finetune})")
        report["finetune"] = finetune_section(records, run, clip_nn, emb, ft_runs, exclude)
    else:
        report["finetune"] = {}

    say("plots")
    plots = {}
    plots["grounding"] = "grounding.png"
    plot_grounding(report["grounding"], os.path.join(workdir, plots["grounding"]))
    plots["localization"] = "localization.png"
    plot_localization(errors, masks, os.path.join(workdir, plots["localization"]))
    if report["finetune"]:
        plots["finetune"] = "finetune.png"
        plot_finetune(report["finetune"], os.path.join(workdir, plots["finetune"]))
    gt_path = ground_truth or _default_ground_truth(config)
    gt = load_ground_truth(gt_path)
    report["ground_truth"] = gt_path if gt else None
    maps = []
    test_takes = sorted(set(records.meta["take_name"][test_rows].tolist()))
    ft_takes = [t for t in report["finetune"] if t != POOLED]
    for take, kind in [(test_takes[0], "test")] + ([(ft_takes[0], "ft")] if ft_takes else []):
        kitchen = str(records.meta["kitchen"][records.rows(takes=[take])][0])
        rows, slots = pick_map_examples(records, take)
        if kind == "test":
            shown = {k: preds[k] for k in ("slap", "clip_nn")}
            what = "SLAP vs CLIP-NN"
        else:
            in_kitchen = records.rows(kitchens=[kitchen])
            shown = {"base": run.grid(emb, records, in_kitchen)}
            for k, wd in report["finetune"][take]["runs"].items():
                shown[k] = Run(wd).grid(emb, records, in_kitchen)
            what = "base vs fine-tuned on this take"
        kitchen_gt = gt["kitchens"].get(kitchen) if gt else None
        traj = records.meta["position"][records.rows(takes=[take])]
        panels = map_panels(
            records, shown, take, rows, slots, thumbnails(records, rows), demo=kind == "ft"
        )
        name = f"map_{kind}_{take}.png".replace("/", "_")
        plot_map(os.path.join(workdir, name), f"{kitchen}: {what}", kitchen_gt, traj, panels)
        maps.append({"file": name, "kitchen": kitchen, "take": take, "kind": kind})
    plots["maps"] = maps
    report["plots"] = plots
    report["seconds"] = round(time.time() - t0, 1)

    report = _jsonable(report)
    files.atomic_write_text(os.path.join(workdir, "report.json"), json.dumps(report, indent=2))
    files.atomic_write_text(os.path.join(workdir, "report.md"), render_markdown(report))
    say(f"report: {os.path.join(workdir, 'report.md')}")
    return report


def _pct(res) -> str:
    if not res or not res.get("n"):
        return "—"
    lo, hi = res["ci95"]
    return f"{res['accuracy'] * 100:.1f}% [{lo * 100:.0f}, {hi * 100:.0f}] (n={res['n']})"


def _p(p) -> str:
    if p is None:
        return "—"
    return "< 0.001" if p < 1e-3 else f"{p:.3f}"


def _mean_or_inf(s) -> float:
    return s["mean"] if s and s.get("n") and s.get("mean") is not None else float("inf")


def render_markdown(r: dict) -> str:
    """report.md from the report dict."""
    names = [k for k in ("clip_nn", "slap_ev_frozen", "slap") if k in r["grounding"]["methods"]]
    out = [
        f"# SLAP evaluation: {os.path.basename(r['run'])}",
        "",
        f"- run: `{r['run']}`"
        + (f"; E_V-frozen run: `{r['frozen_run']}`" if "frozen_run" in r else ""),
        f"- data: `{r['data_dir']}`; test kitchens: {', '.join(r['test_kitchens'])}",
        f"- CLIP-NN uses the pretrained CLIP `{r['clip']}`",
        "",
        "## Affordance grounding",
        "",
        f"{r['grounding']['images']} held-out images with an active task; three tasks of the "
        "take per image (the active one and two others, drawn with seed "
        f"{r['seed']}); chance {r['grounding']['chance'] * 100:.1f}%. SLAP picks the task whose "
        "predicted region is nearest the viewer (smallest d_F to a point region at the camera, "
        "sqrt(|mu|² + 2σ²)); CLIP-NN the highest image-text cosine similarity. The same rule on "
        "the true regions gives the ceiling the rule allows. Accuracy [95% Wilson interval]; "
        "p from a one-sided binomial test against chance.",
        "",
    ]
    rows = []
    for k in [*names, "truth"]:
        m = r["grounding"]["methods"][k]
        rows.append(
            [
                METHOD_LABELS.get(k, "true regions (ceiling)"),
                _pct(m),
                _p(m["p_vs_chance"]),
                _pct(m["active_seen"]),
                _pct(m["active_unseen"]),
            ]
        )
    out += [
        markdown_table(
            ["method", "accuracy", "p vs chance", "active task seen", "active task unseen"], rows
        ),
        "",
        f"![grounding]({r['plots']['grounding']})",
        "",
    ]

    loc = r["localization"]
    out += [
        "## Task localization (Table I)",
        "",
        "d_F (m) on unseen images × unseen tasks, mean ± std over image-task pairs.",
        "",
    ]
    cols = [
        k
        for k in ("clip_nn", "slap_ev_frozen", "slap")
        if k in loc["cells"]["unseen_image_unseen_task"]
    ]
    rows = []
    for kitchen, per in loc["per_kitchen"].items():
        best = min(cols, key=lambda c: _mean_or_inf(per.get(c)))
        rows.append(
            [kitchen]
            + [(f"**{fmt_stat(per.get(c))}**" if c == best else fmt_stat(per.get(c))) for c in cols]
            + [str(per[cols[0]]["n"])]
        )
    allc = loc["cells"]["unseen_image_unseen_task"]
    rows.append(["*all*"] + [fmt_stat(allc[c]) for c in cols] + [str(allc[cols[0]]["n"])])
    out += [
        markdown_table(["kitchen"] + [f"{METHOD_LABELS[c]} d_F ↓" for c in cols] + ["pairs"], rows),
        "",
    ]
    out += [
        "Paired t-test across unseen tasks (each task's d_F averaged over the held-out "
        "images of its take; scipy.stats.ttest_rel, two-sided):",
        "",
    ]
    rows = []
    for key, t in loc["tests"].items():
        a, b = key.split("_vs_")
        rows.append(
            [
                f"{METHOD_LABELS[a]} vs {METHOD_LABELS[b]}",
                f"{t['mean_a']:.3f} vs {t['mean_b']:.3f}",
                f"t({t['dof']}) = {t['t']:.3f}" if t["t"] is not None else "—",
                _p(t["p"]),
            ]
        )
    out += [markdown_table(["comparison", "mean d_F (m)", "t", "p"], rows), ""]
    out += ["All three cells, mean ± std (median) over pairs:", ""]
    rows = []
    for cell, per in loc["cells"].items():
        rows.append(
            [CELL_TITLES[cell]]
            + [f"{fmt_stat(per[c])} ({per[c]['median']:.2f})" if per[c]["n"] else "—" for c in cols]
            + [str(per[cols[0]]["n"])]
        )
    out += [
        markdown_table(["cell"] + [METHOD_LABELS[c] for c in cols] + ["pairs"], rows),
        "",
        f"![localization]({r['plots']['localization']})",
        "",
    ]

    rep = r["rephrasing"]
    out += [
        "## Rephrasing stability",
        "",
        f"{rep['pairs']} pairs (held-out image, unseen task), {rep['phrasings_per_task']:.1f} "
        "phrasings per task on average (the description and the dataset's rephrasings). Spread: "
        "RMS horizontal distance of the predicted positions to their mean, averaged over pairs.",
        "",
        markdown_table(
            ["method", "spread (m) ↓"],
            [[METHOD_LABELS[k], fmt_stat(v, 3)] for k, v in rep["methods"].items()],
        ),
        "",
    ]

    out += ["## Per-scene fine-tuning (Table III)", ""]
    ft = r["finetune"]
    if not ft:
        out += [
            "No fine-tuning runs were given (`--finetune DIR`, made by "
            "`experiments/finetune_head.py` / `finetune_all.py`).",
            "",
        ]
    else:
        out += [
            "Each fine-tuning run starts from the base run and trains on every image of one "
            "demonstration take (its seen tasks). d_F (m), mean ± std over pairs. (a) The "
            "demonstration's unseen tasks on all of its images (the paper's setting: same "
            "activity, tasks not in the demonstration's training pairs):",
            "",
            finetune_table(ft, "demo_unseen"),
            "",
        ]
        if any("other_takes" in v for v in ft.values()):
            out += [
                "(b) Every task of the kitchen's other takes (other activities) on their images:",
                "",
                finetune_table(ft, "other_takes"),
                "",
            ]
        notes = sorted({v["kitchen"] for v in ft.values() if not v["held_out_of_base"]})
        if notes:
            out += [f"Note: {', '.join(notes)} was not held out of the base run's training.", ""]
        out += [f"![finetune]({r['plots']['finetune']})", ""]

    out += [
        "## Maps",
        "",
        "Top-down world view: stations (synthetic ground truth, when known), the take's path "
        "(grey), the camera (triangle and heading), and per task the true region (solid "
        "circle of radius σ) and the predictions (dashed/dotted).",
        "",
    ]
    for m in r["plots"]["maps"]:
        out += [f"![{m['take']}]({m['file']})", ""]
    if not r.get("ground_truth"):
        out += ["(No synthetic ground truth for this dataset: maps without stations.)", ""]
    out += [f"Evaluation took {r['seconds']:.0f} s.", ""]
    return "\n".join(out)


# =============================================================================
# Command line
# =============================================================================


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slapjax eval",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--exp", default="synthetic", help="experiment name (workdir runs/<exp>)")
    parser.add_argument("--workdir", default=None, help="run folder (default: runs/<exp>)")
    parser.add_argument(
        "--frozen",
        default=None,
        help="E_V-frozen run (default: <workdir>_ev_frozen if it exists; 'none': skip)",
    )
    parser.add_argument(
        "--finetune",
        default=None,
        help="folder of fine-tuning runs (default: <workdir>_ft if it exists; 'none': skip)",
    )
    parser.add_argument(
        "--clip", default=None, help="pretrained CLIP for CLIP-NN (default: the run's clip.init)"
    )
    parser.add_argument("--ground-truth", default=None, help="synth_ground_truth.json for the maps")
    parser.add_argument("--data", default=None, help="TFDS dir (default: the run's data.dir)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the grounding draws")
    parser.add_argument("--batch-size", type=int, default=64)
    args = parser.parse_args(argv)
    workdir = (args.workdir or os.path.join("runs", args.exp)).rstrip("/")

    def default(flag, suffix):
        if flag == "none":
            return None
        if flag:
            return flag
        return workdir + suffix if os.path.exists(workdir + suffix) else None

    try:
        evaluate(
            workdir,
            frozen=default(args.frozen, "_ev_frozen"),
            finetune=default(args.finetune, "_ft"),
            clip=args.clip,
            ground_truth=args.ground_truth,
            data_dir=args.data,
            seed=args.seed,
            batch_size=args.batch_size,
        )
    except (EvalError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
