"""CLIP-NN, the paper's whole-scene baseline (Sec. III-B).

For a task of a take, CLIP-NN looks at every image of that take (no
train/test split: it is given the whole scene), picks the frame c whose
*pretrained* CLIP image embedding has the highest cosine similarity with the
task's CLIP text embedding, and predicts the viewer's position at c. Seen from
a query image, that world position is moved into the query's egocentric frame.
Its region sigma is one number per take: the mean of the fitted sigmas of the
take's tasks.

    clip_config, clip_params = baseline.load_clip(config.clip.init)
    frames, sim = baseline.best_frames(image_emb, image_take, text_emb, text_take)
    mu, sigma = baseline.predict_ego(position[frames], take_sigma[text_take], origin, yaw)

Everything here is a pure function over arrays, so the evaluation can reuse
embeddings it computed once; only `load_clip` touches a checkpoint.
"""

from __future__ import annotations

import os

import numpy as np

from slapjax import geometry


class BaselineError(ValueError):
    """The baseline cannot run (no pretrained CLIP, no images of a take)."""


def load_clip(path: str, dtype: str = "float32"):
    """(ClipConfig, params) of the pretrained CLIP at `path` (the run's `config.clip.init`)."""
    from slapjax import clip as clip_lib

    if not path:
        raise BaselineError(
            "CLIP-NN needs the pretrained CLIP the run started from, but the run's "
            "config.clip.init is empty (trained from random towers); pass --clip PATH"
        )
    if not os.path.exists(path):
        raise BaselineError(
            f"CLIP-NN: the pretrained CLIP {path!r} (config.clip.init) does not exist; "
            "run from the folder the run was trained in, or pass --clip PATH"
        )
    clip_config, params = clip_lib.load(path)
    return clip_config.replace(dtype=dtype), params


def cosine_similarity(a, b) -> np.ndarray:
    """[N, M] cosine similarities between rows of a [N, D] and b [M, D]."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    return a @ b.T


def best_frames(image_emb, image_take, text_emb, text_take) -> tuple[np.ndarray, np.ndarray]:
    """For each text, the row of the most similar image of its own take.

    image_emb [N, D] with image_take [N]; text_emb [M, D] with text_take [M].
    Returns (rows [M] int64 into the N images, similarity [M]). Ties go to the
    first image in row order.
    """
    image_take = np.asarray(image_take)
    text_take = np.asarray(text_take)
    sim = cosine_similarity(text_emb, image_emb)  # [M, N]
    same = text_take[:, None] == image_take[None, :]
    missing = sorted(set(text_take[~same.any(axis=1)].tolist()))
    if missing:
        raise BaselineError(f"CLIP-NN: take(s) {missing} have texts but no images")
    sim = np.where(same, sim, -np.inf)
    rows = np.argmax(sim, axis=1)
    return rows, sim[np.arange(len(rows)), rows]


def take_sigmas(tasks: list[dict], num_takes: int) -> np.ndarray:
    """[num_takes] mean fitted sigma of each take's tasks (NaN for a take with none)."""
    total = np.zeros(num_takes)
    count = np.zeros(num_takes)
    for task in tasks:
        total[task["take_index"]] += float(task["sigma"])
        count[task["take_index"]] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def predict_ego(world_position, sigma, origin, yaw) -> tuple[np.ndarray, np.ndarray]:
    """The baseline's regions seen from query frames.

    world_position [..., 3] (the viewer at the best frame) and sigma [...],
    broadcast against the query frames' origin [..., 3] and yaw [...].
    Returns (mu_ego [..., 3], sigma [...]) in float32.
    """
    mu = geometry.world_to_ego(world_position, origin, yaw)
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), mu.shape[:-1])
    return mu.astype(np.float32), sigma.astype(np.float32)
