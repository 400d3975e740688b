"""E_L is frozen, so every task string is embedded once and looked up after.

`TextCache` holds the normalised embeddings of every distinct string
(descriptions and rephrasings) of a task table, and for every task the indices
of its strings: position 0 is the description, the rest its rephrasings. The
training step gathers from these arrays; the text tower never runs inside it.

`Strings` is the same idea for strings met one call at a time (a predictor, an
evaluation): it embeds each distinct string once and looks it up after.

The jitted text tower is built once per CLIP config (`text_tower`) and every
batch is padded to one size, so it traces once however many calls embed
strings.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from slapjax import clip as clip_lib
from slapjax import model as model_lib


@dataclasses.dataclass
class TextCache:
    strings: list[str]  # distinct strings
    embeddings: np.ndarray  # float32 [S, D], L2-normalised
    task_strings: np.ndarray  # int32 [num_tasks, R]: string indices, padded with 0
    task_num_strings: np.ndarray  # int32 [num_tasks]: 1 + number of rephrasings

    def index(self, text: str) -> int:
        return self._lookup[text]

    def __post_init__(self):
        self._lookup = {s: i for i, s in enumerate(self.strings)}


@functools.cache
def text_tower(clip_config):
    """The jitted E_L of `clip_config`: (params, token ids [N, L]) -> normalised [N, D].

    One per config (ClipConfig is hashable), so it traces once per batch shape
    for the life of the process instead of once per call.
    """
    return jax.jit(lambda p, ids: model_lib.text_embeddings(p, clip_config, ids))


def embed_strings(
    clip_params, clip_config, strings, batch_size: int = 256, progress: bool = True
) -> np.ndarray:
    """Normalised text embeddings [len(strings), D] of a list of strings."""
    fn = text_tower(clip_config)
    out = []
    # Pad every chunk to the same size so the tower compiles once.
    chunks = range(0, len(strings), batch_size)
    for start in tqdm(chunks, desc="text embeddings", disable=not progress or len(chunks) < 2):
        chunk = list(strings[start : start + batch_size])
        ids = np.asarray(clip_lib.tokenize(chunk + [""] * (batch_size - len(chunk))), np.int32)
        out.append(np.asarray(fn(clip_params, jnp.asarray(ids)))[: len(chunk)])
    if not out:
        return np.zeros((0, clip_config.projection_dim), np.float32)
    return np.concatenate(out).astype(np.float32)


class Strings:
    """E_L embeddings of any strings, each distinct string embedded once.

    E_L is frozen, so an embedding never goes stale: the cache lives as long as
    the object. Each call embeds only the strings it has not seen, in one
    `embed_strings` call, in their first-seen order. `cache` ({string: [D]})
    may be shared by towers known to be identical.
    """

    def __init__(self, clip_params, clip_config, cache: dict | None = None):
        self.clip_params, self.clip_config = clip_params, clip_config
        self._cache: dict[str, np.ndarray] = {} if cache is None else cache

    def __call__(self, strings) -> np.ndarray:
        """[len(strings), D] float32, L2-normalised."""
        strings = [str(s) for s in strings]
        missing = list(dict.fromkeys(s for s in strings if s not in self._cache))
        if missing:
            emb = embed_strings(self.clip_params, self.clip_config, missing, progress=False)
            self._cache.update(zip(missing, emb, strict=True))
        if not strings:
            return np.zeros((0, self.clip_config.projection_dim), np.float32)
        return np.stack([self._cache[s] for s in strings]).astype(np.float32)


def build(clip_params, clip_config, tasks: list[dict], progress: bool = True) -> TextCache:
    """A cache for `tasks` (dicts with `description` and `rephrasings`)."""
    strings, lookup, per_task = [], {}, []
    for task in tasks:
        idx = []
        for text in [task["description"], *task.get("rephrasings", [])]:
            if text not in lookup:
                lookup[text] = len(strings)
                strings.append(text)
            if lookup[text] not in idx:
                idx.append(lookup[text])
        per_task.append(idx)
    width = max([len(i) for i in per_task] + [1])
    table = np.zeros((len(tasks), width), np.int32)
    for t, idx in enumerate(per_task):
        table[t, : len(idx)] = idx
    return TextCache(
        strings=strings,
        embeddings=embed_strings(clip_params, clip_config, strings, progress=progress),
        task_strings=table,
        task_num_strings=np.asarray([len(i) for i in per_task], np.int32),
    )
