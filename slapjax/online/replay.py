"""The replay buffer: examples of the run's own training data, mixed into every update.

Drawn once from the records the run trained on (its kitchens and takes, `heldout` False),
`size` of them at random (seeded), decoded with `input_pipeline.decode_examples`. Batches
walk a fresh seeded permutation per epoch; `position` (examples handed out so far) is the
whole of its state, so a restored buffer hands out the same examples an uninterrupted one
would.
"""

from __future__ import annotations

import numpy as np

from slapjax import input_pipeline, train_step
from slapjax.selection import Selection

FIELDS = ("image", "target_mean", "target_sigma", "task_index", "task_seen", "task_mask")


class ReplayBuffer:
    """Arrays [N, ...] of training examples: `pair_mask` [N, T] marks their training pairs."""

    def __init__(self, arrays: dict[str, np.ndarray], seed: int, position: int = 0):
        self.arrays = arrays
        self.seed = int(seed)
        self.position = int(position)
        self.n = len(arrays["target_mean"]) if arrays else 0

    @classmethod
    def from_run(cls, config, data_dir: str, size: int, seed: int) -> ReplayBuffer:
        """`size` (0: none) random training records of the run whose config is `config`."""
        if size <= 0:
            return cls({}, seed)
        selection = Selection.from_config(config)
        rows = input_pipeline.select_examples(data_dir, heldout=False, **selection.loader_args())
        if not len(rows):
            raise ValueError(f"{data_dir}: the run's selection keeps no training records to replay")
        rng = np.random.default_rng([int(seed), 7])
        rows = np.sort(rng.choice(rows, min(int(size), len(rows)), replace=False))
        arrays = input_pipeline.decode_examples(data_dir, rows, features=FIELDS)
        arrays["heldout"] = np.zeros(len(rows), bool)
        arrays["pair_mask"] = train_step.pair_mask(arrays)
        arrays["example_index"] = rows.astype(np.int64)
        return cls(arrays, seed)

    def pad(self, num_targets: int, embed=None) -> None:
        """Task slots padded to `num_targets` (no pairs, task 0); with `embed`, the images
        replaced by their embeddings `image_emb` (E_V frozen: computed once)."""
        a = self.arrays
        if not a:
            return
        for key, fill in (("target_mean", 0.0), ("target_sigma", 1.0), ("task_index", 0)):
            width = [(0, 0), (0, num_targets - a[key].shape[1])] + [(0, 0)] * (a[key].ndim - 2)
            a[key] = np.pad(a[key], width, constant_values=fill)
        a["pair_mask"] = np.pad(
            a["pair_mask"], [(0, 0), (0, num_targets - a["pair_mask"].shape[1])]
        )
        a["task_index"] = np.where(a["task_index"] < 0, 0, a["task_index"]).astype(np.int32)
        if embed is not None:
            a["image_emb"] = embed(a["image"])
            del a["image"]

    def __len__(self) -> int:
        return self.n

    def indices(self, count: int) -> np.ndarray:
        """The next `count` record positions of the per-epoch permutations (advances)."""
        out = []
        while len(out) < count:
            epoch, offset = divmod(self.position, self.n)
            perm = np.random.default_rng([self.seed, 11, epoch]).permutation(self.n)
            take = perm[offset : offset + count - len(out)]
            out.extend(take.tolist())
            self.position += len(take)
        return np.asarray(out, np.int64)
