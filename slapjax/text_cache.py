"""E_L is frozen, so every task string is embedded once and looked up after.

`TextCache` holds the normalised embeddings of every distinct string
(descriptions and rephrasings) of a task table, and for every task the indices
of its strings: position 0 is the description, the rest its rephrasings. The
training step gathers from these arrays; the text tower never runs inside it.
"""

from __future__ import annotations

import dataclasses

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


def embed_strings(
    clip_params, clip_config, strings, batch_size: int = 256, progress: bool = True
) -> np.ndarray:
    """Normalised text embeddings [len(strings), D] of a list of strings."""
    fn = jax.jit(lambda p, ids: model_lib.text_embeddings(p, clip_config, ids))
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
