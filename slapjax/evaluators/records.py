"""The records evaluation runs on, and their image and text embeddings, computed once.

`Records` is every example of the dataset in record order with its metadata
columns (`input_pipeline.example_metadata`, checked against `dataset_schema`) and the
task table. `Embeddings` keeps one image embedding per record and one text embedding
per string for each distinct tower: runs that share a tower (every run shares the frozen E_L;
the E_V-frozen run and CLIP-NN share the pretrained E_V) share its embeddings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable

import jax
import numpy as np
from tqdm import tqdm

from slapjax import dataset_schema as schema
from slapjax import input_pipeline, text_cache
from slapjax import model as model_lib
from slapjax.selection import Selection


class EvalError(RuntimeError):
    """The evaluation cannot run (missing run, data, or pretrained CLIP)."""


@dataclasses.dataclass
class Records:
    """Every record of the dataset (record order) with its metadata columns."""

    data_dir: str
    meta: dict  # columns from input_pipeline.example_metadata (dataset_schema.METADATA_COLUMNS)
    table: dict  # tasks.json

    def __post_init__(self):
        # Columns made by hand (tests) may lack `still`: every frame is then still, as in a
        # dataset built before the flag.
        if "still" not in self.meta and "kitchen" in self.meta:
            self.meta = dict(self.meta, still=np.ones(len(self.meta["kitchen"]), bool))

    @classmethod
    def load(cls, data_dir: str) -> Records:
        if not os.path.exists(data_dir):
            raise EvalError(f"data dir {data_dir!r} (config.data.dir of the run) does not exist")
        meta = dict(input_pipeline.example_metadata(data_dir))
        missing = [c for c in schema.REQUIRED_COLUMNS if c not in meta]
        if missing:
            raise EvalError(
                f"{schema.dataset_dir(data_dir)}: the dataset has no {', '.join(missing)} "
                "(not a `python -m data_pipeline build` dataset of this version?)"
            )
        table = schema.load_task_table(data_dir)
        return cls(data_dir, meta, table)

    @property
    def n(self) -> int:
        return len(self.meta["kitchen"])

    @property
    def tasks(self) -> list[dict]:
        return self.table["tasks"]

    def rows(self, *, kitchens=None, exclude_kitchens=(), takes=None) -> np.ndarray:
        """[N] bool: records of `kitchens` (None: all), not excluded, of `takes` (None: all)."""
        return self.selected(
            Selection(tuple(kitchens or ()), tuple(exclude_kitchens), tuple(takes or ()))
        )

    def selected(self, selection: Selection) -> np.ndarray:
        """[N] bool: the records a `Selection` keeps."""
        return selection.rows(self.meta["kitchen"], self.meta["take_name"])

    @property
    def has_modes(self) -> bool:
        """Whether the dataset holds the tasks' modes (`target_modes`; older ones do not)."""
        return "target_modes" in self.meta

    def true_modes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every pair's true mixture: (weights [N, T, K], mu [N, T, K, 3], sigma, mask [N, T, K]).

        From `target_modes` / `target_mode_mask` (rectified like `target_mean`) when
        the dataset has them; otherwise each target is its one mode (K = 1).
        Padding modes have weight 0.
        """
        if not self.has_modes:
            mean, sigma = self.meta["target_mean"], self.meta["target_sigma"]
            return (
                np.ones(sigma.shape + (1,)),
                np.asarray(mean, np.float64)[:, :, None],
                np.asarray(sigma, np.float64)[:, :, None],
                np.ones(sigma.shape + (1,), bool),
            )
        modes = np.asarray(self.meta["target_modes"], np.float64)
        mask = np.asarray(self.meta["target_mode_mask"], bool)
        return np.where(mask, modes[..., 0], 0.0), modes[..., 1:4], modes[..., 4], mask

    def mode_counts(self) -> np.ndarray:
        """[N, T] number of true modes of every pair (1 for datasets without modes)."""
        return self.true_modes()[3].sum(-1)

    def mask(self, rows) -> np.ndarray:
        """[N] bool from record indices."""
        m = np.zeros(self.n, bool)
        m[np.asarray(rows, np.int64)] = True
        return m


def fingerprint(tree, keys, extra="") -> str:
    """Hash of the leaves under `keys` of a parameter dict (identical towers share embeddings)."""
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
        self._texts: dict[str, dict[str, np.ndarray]] = {}  # tower -> {string: embedding}
        self._fns: dict[str, object] = {}

    def images(self, clip_params, clip_config, rows: np.ndarray) -> np.ndarray:
        """[N, D] normalised E_V embeddings, filled (at least) for the records in `rows`."""
        key = fingerprint(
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
        # Whole kitchens through the eval loader; only the records still missing are kept.
        kitchens = sorted(set(self.records.meta["kitchen"][todo].tolist()))
        wanted = set(np.flatnonzero(todo).tolist())
        loader = input_pipeline.make_eval_loader(
            self.records.data_dir,
            batch_size=self.batch_size,
            kitchens=kitchens,
            process_index=0,
            process_count=1,
        )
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

    def embed_images(self, clip_params, clip_config, images) -> np.ndarray:
        """[N, D] normalised E_V embeddings of images that are not records (uint8 [N, S, S, 3],
        e.g. rendered robot views), `batch_size` at a time (each batch padded to it)."""
        images = np.asarray(images, np.uint8)
        fn_key = repr(clip_config)
        if fn_key not in self._fns:
            self._fns[fn_key] = jax.jit(
                lambda p, im: model_lib.image_embeddings(p, clip_config, im)
            )
        fn, b = self._fns[fn_key], self.batch_size
        out = np.zeros((len(images), clip_config.projection_dim), np.float32)
        for i in range(0, len(images), b):
            chunk = images[i : i + b]
            padded = np.concatenate([chunk, np.zeros((b - len(chunk), *chunk.shape[1:]), np.uint8)])
            out[i : i + len(chunk)] = np.asarray(fn(clip_params, padded))[: len(chunk)]
        return out

    def texts(self, clip_params, clip_config, strings: list[str]) -> np.ndarray:
        """[len(strings), D] normalised E_L embeddings, each distinct string embedded once."""
        key = fingerprint(clip_params, ("text_model", "text_projection"), repr(clip_config.text))
        cache = self._texts.setdefault(key, {})
        return text_cache.Strings(clip_params, clip_config, cache)(strings)


@dataclasses.dataclass
class Context:
    """What every section of the report reads; built once by `report.evaluate`."""

    workdir: str  # the evaluated run; figures are written here
    config: object  # its config (ml_collections)
    records: Records
    emb: Embeddings
    selection: Selection  # the run's kitchens and takes: the test records
    test_rows: np.ndarray  # [N] bool
    seed: int
    methods: dict  # name -> methods.Slap | methods.ClipNN
    preds: dict  # name -> methods.Prediction over test_rows
    finetune_dir: str | None = None
    ground_truth: str | None = None  # the --ground-truth flag
    say: Callable[[str], None] = print
    modes_dir: str | None = None  # the --modes flag: a mixture run (model.modes > 1)
    cache: dict = dataclasses.field(default_factory=dict)  # what compute leaves for plot
