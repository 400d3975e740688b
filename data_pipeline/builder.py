# Over 500 lines: the builder and the one place that rectifies every target (regions, modes).
"""TFDS dataset of pre-rectified SLAP examples, built from prepared scenes.

    python -m data_pipeline build --data DATA_DIR [--seed 0] [--max-modes 3] [--out TFDS_DIR]
    python -m data_pipeline build --data DATA_DIR1 DATA_DIR2 ... --out TFDS_DIR
    build(data_dir, out=None, seed=0, ...) -> the dataset folder

reads `DATA_DIR/scenes/<take_name>/scene.json` (+ `frames/`, see
`data_pipeline.scene`) and writes an `array_record` TFDS dataset to
`TFDS_DIR/slap_scenes/<config>/<version>/` (default TFDS_DIR: DATA_DIR/tfds),
with no TensorFlow involved: images go in as the prepared JPEG bytes, and
reading is through `tfds.builder_from_directory(...).as_data_source()` (see
`slapjax.input_pipeline`).

One example per kept image, holding every task of its take as a target already
moved into that image's egocentric frame (docs/conventions.md, "Pairs"):

  image          uint8 [S, S, 3]  JPEG as prepared (S = the scenes' image_size)
  kitchen        str              "<university>/<physical_setting_uid>"
  kitchen_index  int32            index into tasks.json "kitchens"
  take_name      str
  take_index     int32            index into tasks.json "takes"
  frame_index    int32            video frame index within the take
  position       float32 [3]      camera centre, world frame
  yaw            float32          egocentric frame's yaw (rad)
  heldout        bool             in the take's held-out consecutive block
  still          bool             the frame is still (scene.json frames[].still;
                                  True for scenes prepared with --images still)
  target_mean    float32 [T, 3]   task region means in this image's ego frame
  target_sigma   float32 [T]      task region sigmas (a yaw + shift keeps them)
  task_index     int32 [T]        global index into tasks.json "tasks"
  task_seen      bool [T]         task is in the take's seen split
  task_mask      bool [T]         real target (False: padding)
  active_target  int32            target slot of the task being done in this
                                  image, -1 if none
  target_modes   float32 [T, K, 5] per task slot, per mode: (weight, mean x,
                                  y, z, sigma), the mean in this image's ego
                                  frame like target_mean; by decreasing weight
  target_mode_mask  bool [T, K]   real mode (False: padding)
  target_heading float32 [T, 2]   per task slot: (mean, kappa) of its scene.json
                                  `heading`, the mean moved into this image's
                                  ego frame (`slapjax.headings.to_ego`: world
                                  yaw minus the image's yaw, wrapped)
  target_mode_heading  float32 [T, K, 2]  the same per mode

T is the largest number of tasks of any take; padded slots have mean 0,
sigma 1 (a harmless finite value), task_index -1 and both flags False. K is
the build's `max_modes` (default 3, recorded as "num_modes" in tasks.json
and the metadata); a task's modes are its scene.json `modes` (a scene
without them: its one region, weight 1), and more than K of them is an error
naming the scene. Padding modes have weight 0 and the slot's target mean and
sigma (so a padded slot's modes are all weight 0, mean 0, sigma 1). The
heading features (`dataset_schema.HEADING_FEATURES`) are written when the
scenes' tasks have headings (prepared since headings exist) and left out when
none has (older scenes: the dataset is as before); a build mixing the two
leaves them out, with a warning naming the scenes without. Their padding
(slots, modes) is (0, 0): mean 0, kappa 0 (no preferred direction). The
one split, `train`, holds every example; the trainer selects by the flags,
whose seeded draw `data_pipeline.splits` describes.

Several DATA_DIRs (`--data` repeated or given several folders, e.g. the
shards of `prepare --shard`, or a shell glob) are built as the union of their
scenes: the same dataset, example for example, as one folder holding them all
would give. A take prepared in two of them is an error naming both; TFDS_DIR
(`--out`) must then be given.

`tasks.json` (`slapjax.dataset_schema.TASK_TABLE`), written inside the dataset
folder (so it appears with the dataset, atomically), is the side table of task
texts (its fields: `data_pipeline.splits`), plus "num_modes" (K) and each
task's world-frame "modes" ([{weight, mean, sigma}], as in scene.json), and, in a
dataset with headings, each task's and mode's world-frame "heading". The
split parameters are also in the dataset's metadata (metadata.json), with
"images" ("all" when some scene was prepared with --images all, else "still")
and "num_still_images".
`max_modes` is not part of the config name: building another K into the same
TFDS_DIR needs --overwrite.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import logging as pylogging
import os
import pathlib
import shutil
import sys
import tempfile
from collections.abc import Sequence

import numpy as np
import tensorflow_datasets as tfds
from absl import logging
from etils import epath
from PIL import Image

from data_pipeline.scene import (
    SceneError,
    frame_still,
    load_scenes,
    missing_folders,
    task_modes,
)
from data_pipeline.splits import (
    DEFAULT_HELDOUT_FRACTION,
    DEFAULT_SEEN_FRACTION,
    config_name,
    make_plan,
)
from slapjax import headings
from slapjax import regions_np as regions
from slapjax.dataset_schema import DATASET_INFO, TASK_TABLE

# Values of a padded target slot: finite, so that a masked loss can never
# produce NaN through 0 * inf.
_PAD_SIGMA = 1.0


def _read_jpeg(path: pathlib.Path, size: int) -> bytes:
    """The JPEG's bytes, after checking that it decodes to a [size, size] RGB image."""
    try:
        data = path.read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            fmt, dims, mode = im.format, im.size, im.mode
            im.load()  # catches truncated files, which the header alone does not
    except Image.UnidentifiedImageError as e:
        raise SceneError([f"{path}: not a JPEG (no image format recognised)"]) from e
    except OSError as e:
        raise SceneError([f"{path}: unreadable image: {e}"]) from e
    if fmt != "JPEG" or dims != (size, size) or mode != "RGB":
        raise SceneError(
            [
                f"{path}: expected a {size}x{size} RGB JPEG (scene image_size), "
                f"got {fmt} {dims[0]}x{dims[1]} {mode}"
            ]
        )
    return data


# ----------------------------------------------------------------------------
# The builder.
# ----------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class SlapConfig(tfds.core.BuilderConfig):
    """Split parameters; they are part of the config name, so builds don't collide."""

    seed: int = 0
    seen_fraction: float = DEFAULT_SEEN_FRACTION
    heldout_fraction: float = DEFAULT_HELDOUT_FRACTION


class SlapScenes(tfds.core.GeneratorBasedBuilder):
    """One example per kept image of the prepared scenes (see the module docstring)."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}

    # TFDS 4.9 finds a builder's source through `importlib_resources`, a package
    # it only declares for Python < 3.9; naming the file directly avoids it.
    @tfds.core.utils.classproperty
    @classmethod
    def code_path(cls) -> epath.Path:
        return epath.Path(__file__)

    def __init__(
        self,
        *,
        scenes_dir,  # DATA_DIR holding scenes/, or several (TFDS's `data_dir` is where it writes)
        seed: int = 0,
        seen_fraction: float = DEFAULT_SEEN_FRACTION,
        heldout_fraction: float = DEFAULT_HELDOUT_FRACTION,
        max_modes: int = regions.MAX_MODES,
        **kwargs,
    ):
        if not 0.0 <= seen_fraction <= 1.0:
            raise ValueError(f"seen_fraction must be in [0, 1], got {seen_fraction}")
        if not 0.0 <= heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if isinstance(max_modes, bool) or not isinstance(max_modes, int) or max_modes < 1:
            raise ValueError(f"max_modes must be a positive integer, got {max_modes!r}")
        # The feature shapes (T, S, K) depend on the scenes, and `_info` runs inside
        # the base constructor, so the plan is made first.
        scenes = load_scenes(scenes_dir)
        _check_num_modes(scenes, max_modes)
        self._headings = scenes_have_headings(scenes)
        self._plan = make_plan(
            scenes,
            seed=seed,
            seen_fraction=seen_fraction,
            heldout_fraction=heldout_fraction,
        )
        self._max_modes = max_modes
        config = SlapConfig(
            name=config_name(seed, seen_fraction, heldout_fraction),
            description=(
                f"seed={seed}, seen_fraction={seen_fraction}, heldout_fraction={heldout_fraction}"
            ),
            seed=seed,
            seen_fraction=seen_fraction,
            heldout_fraction=heldout_fraction,
        )
        kwargs.setdefault("file_format", "array_record")
        # Every config is made here from the arguments, so TFDS's warning that it
        # is "custom" says nothing; it is filtered out.
        with _without_absl_warning("Using custom data configuration"):
            super().__init__(config=config, **kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        T, S, K = self._plan.num_targets, self._plan.image_size, self._max_modes
        cfg = self.builder_config
        features = tfds.features.FeaturesDict(
            {
                "image": tfds.features.Image(shape=(S, S, 3), encoding_format="jpeg"),
                "kitchen": tfds.features.Text(),
                "kitchen_index": tfds.features.Scalar(np.int32),
                "take_name": tfds.features.Text(),
                "take_index": tfds.features.Scalar(np.int32),
                "frame_index": tfds.features.Scalar(np.int32),
                "position": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                "yaw": tfds.features.Scalar(np.float32),
                "heldout": tfds.features.Scalar(np.bool_),
                "still": tfds.features.Scalar(np.bool_),
                "target_mean": tfds.features.Tensor(shape=(T, 3), dtype=np.float32),
                "target_sigma": tfds.features.Tensor(shape=(T,), dtype=np.float32),
                "task_index": tfds.features.Tensor(shape=(T,), dtype=np.int32),
                "task_seen": tfds.features.Tensor(shape=(T,), dtype=np.bool_),
                "task_mask": tfds.features.Tensor(shape=(T,), dtype=np.bool_),
                "active_target": tfds.features.Scalar(np.int32),
                "target_modes": tfds.features.Tensor(shape=(T, K, 5), dtype=np.float32),
                "target_mode_mask": tfds.features.Tensor(shape=(T, K), dtype=np.bool_),
                # Only from scenes with headings: an older build's features stay as they were.
                **(
                    {
                        "target_heading": tfds.features.Tensor(shape=(T, 2), dtype=np.float32),
                        "target_mode_heading": tfds.features.Tensor(
                            shape=(T, K, 2), dtype=np.float32
                        ),
                    }
                    if self._headings
                    else {}
                ),
            }
        )
        metadata = tfds.core.MetadataDict(
            seed=cfg.seed,
            seen_fraction=cfg.seen_fraction,
            heldout_fraction=cfg.heldout_fraction,
            num_targets=T,
            num_modes=K,
            image_size=S,
            num_kitchens=len(self._plan.kitchens),
            num_takes=len(self._plan.scenes),
            num_tasks=len(self._plan.table["tasks"]),
            images=images_setting(self._plan.scenes),
            num_still_images=sum(frame_still(f) for s in self._plan.scenes for f in s["frames"]),
            task_table=TASK_TABLE,
        )
        return tfds.core.DatasetInfo(
            builder=self,
            description="SLAP examples: one egocentric image with every task of its take as a "
            "target region in the image's egocentric frame.",
            features=features,
            metadata=metadata,
        )

    def _split_generators(self, dl_manager):
        del dl_manager  # everything is local
        # data_path is TFDS's temporary folder here, renamed into place only when
        # the whole dataset is written, so the table appears with the data.
        path = pathlib.Path(os.fspath(self.data_path)) / TASK_TABLE
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(
            json.dumps(_task_table(self._plan, self._max_modes, self._headings), indent=1)
        )
        tmp.rename(path)
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        plan = self._plan
        T = plan.num_targets
        unknown = 0
        for take_index, scene in enumerate(plan.scenes):
            tasks = scene["tasks"]
            K = len(tasks)
            means = np.array([t["mean"] for t in tasks], np.float64)
            sigmas = np.array([t["sigma"] for t in tasks], np.float64)
            slot = {t["id"]: k for k, t in enumerate(tasks)}
            world_modes = _world_modes(tasks, self._max_modes)
            world_headings = _world_headings(tasks, self._max_modes) if self._headings else None
            mode_mask = np.zeros((T, self._max_modes), bool)
            mode_mask[:K] = world_modes[3]
            task_index = np.full(T, -1, np.int32)
            task_index[:K] = plan.task_indices[take_index]
            task_seen = np.zeros(T, bool)
            task_seen[:K] = plan.seen[take_index]
            task_mask = np.arange(T) < K
            start, stop = plan.blocks[take_index]
            kitchen_index = plan.kitchens.index(scene["kitchen"])
            for pos, frame in enumerate(scene["frames"]):
                origin = np.array(frame["position"], np.float64)
                mean_ego, sigma_ego = regions.region_to_ego(means, sigmas, origin, frame["yaw"])
                target_mean = np.zeros((T, 3), np.float32)
                target_mean[:K] = mean_ego
                target_sigma = np.full(T, _PAD_SIGMA, np.float32)
                target_sigma[:K] = sigma_ego
                target_modes = _ego_modes(world_modes, target_mean, target_sigma, frame)
                active = frame.get("task")
                if active is not None and active not in slot:
                    # prepare may drop a task (too few still frames) yet keep its label.
                    unknown += 1
                image = _read_jpeg(scene["_dir"] / frame["file"], plan.image_size)
                heading = {}
                if world_headings is not None:
                    heading = _ego_headings(world_headings, mode_mask, frame["yaw"])
                yield (
                    f"{scene['take_name']}/{frame['index']:06d}",
                    {
                        "image": image,
                        "kitchen": scene["kitchen"],
                        "kitchen_index": kitchen_index,
                        "take_name": scene["take_name"],
                        "take_index": take_index,
                        "frame_index": frame["index"],
                        "position": origin.astype(np.float32),
                        "yaw": np.float32(frame["yaw"]),
                        "heldout": start <= pos < stop,
                        "still": frame_still(frame),
                        "target_mean": target_mean,
                        "target_sigma": target_sigma,
                        "task_index": task_index,
                        "task_seen": task_seen,
                        "task_mask": task_mask,
                        "active_target": slot.get(active, -1),
                        "target_modes": target_modes,
                        "target_mode_mask": mode_mask,
                        **heading,
                    },
                )
        if unknown:
            logging.warning(
                "%d frames name an active task that is not among their take's tasks; "
                "their active_target is -1",
                unknown,
            )


def images_setting(scenes: list[dict]) -> str:
    """The scenes' `prepare --images`: "all" when some frame records `still`, else "still"."""
    return "all" if any("still" in f for s in scenes for f in s["frames"]) else "still"


def _check_num_modes(scenes: list[dict], max_modes: int) -> None:
    """Refuses scenes whose tasks have more modes than the build's K, naming each."""
    problems = [
        f"{scene['_dir'] / 'scene.json'}: tasks[{k}].modes (task {task['id']!r}) has "
        f"{len(task['modes'])} modes, "
        f"more than max_modes={max_modes}; build with --max-modes {len(task['modes'])} "
        "or prepare with a smaller --max-modes"
        for scene in scenes
        for k, task in enumerate(scene["tasks"])
        if len(task.get("modes", ())) > max_modes
    ]
    if problems:
        raise SceneError(problems)


def scenes_have_headings(scenes: list[dict]) -> bool:
    """Whether every task of `scenes` has a `heading`. A mix (scenes prepared before and since
    headings) builds without them, with a warning naming the scenes that lack them."""
    if not any("heading" in t for s in scenes for t in s["tasks"]):
        return False
    without = [s["take_name"] for s in scenes if any("heading" not in t for t in s["tasks"])]
    if without:
        logging.warning(
            "%d of %d scenes have tasks without a heading (prepared before headings: %s); "
            "the dataset is built without target_heading / target_mode_heading. Prepare "
            "them again to have headings",
            len(without),
            len(scenes),
            ", ".join(without[:5]) + (", ..." if len(without) > 5 else ""),
        )
        return False
    return True


def _world_headings(tasks: list[dict], max_modes: int) -> tuple[np.ndarray, np.ndarray]:
    """A take's world-frame headings, float64 (mean, kappa) per task [N, 2] and per mode
    [N, K, 2] (padding modes (0, 0))."""
    task = np.array([[t["heading"]["mean"], t["heading"]["kappa"]] for t in tasks], np.float64)
    modes = np.zeros((len(tasks), max_modes, 2), np.float64)
    for k, t in enumerate(tasks):
        for j, mode in enumerate(task_modes(t)):
            modes[k, j] = mode["heading"]["mean"], mode["heading"]["kappa"]
    return task.reshape(-1, 2), modes


def _ego_headings(world, mode_mask: np.ndarray, yaw: float) -> dict[str, np.ndarray]:
    """One image's `target_heading` [T, 2] and `target_mode_heading` [T, K, 2]: the world
    means moved into its ego frame (`headings.to_ego`), kappa as is, padding (0, 0)."""
    task, modes = world
    n = len(task)
    T, K = mode_mask.shape
    out_task = np.zeros((T, 2), np.float32)
    out_task[:n, 0] = headings.to_ego(task[:, 0], yaw)
    out_task[:n, 1] = task[:, 1]
    out_modes = np.zeros((T, K, 2), np.float32)
    mask = mode_mask[:n]
    out_modes[:n, :, 0] = np.where(mask, headings.to_ego(modes[..., 0], yaw), 0.0)
    out_modes[:n, :, 1] = np.where(mask, modes[..., 1], 0.0)
    return {"target_heading": out_task, "target_mode_heading": out_modes}


def _world_modes(tasks: list[dict], max_modes: int):
    """A take's modes, world frame, padded to K: weights [N, K], means [N, K, 3], sigmas
    [N, K], mask [N, K] for its N tasks; padding modes take the task's own region."""
    n = len(tasks)
    weights = np.zeros((n, max_modes), np.float64)
    means = np.repeat(np.array([t["mean"] for t in tasks], np.float64)[:, None], max_modes, 1)
    sigmas = np.repeat(np.array([t["sigma"] for t in tasks], np.float64)[:, None], max_modes, 1)
    mask = np.zeros((n, max_modes), bool)
    for k, task in enumerate(tasks):
        for j, mode in enumerate(task_modes(task)):
            weights[k, j] = mode["weight"]
            means[k, j] = mode["mean"]
            sigmas[k, j] = mode["sigma"]
            mask[k, j] = True
    return weights, means, sigmas, mask


def _ego_modes(world, target_mean, target_sigma, frame) -> np.ndarray:
    """float32 [T, K, 5] `target_modes` of one image: (weight, mean_ego xyz, sigma) per mode.

    The means move into the image's frame as the single target does (`region_to_ego`); the
    padding modes (and every mode of a padded slot) copy the slot's target_mean/target_sigma.
    """
    weights, means, sigmas, mask = world
    n = len(mask)
    origin = np.array(frame["position"], np.float64)
    mean_ego, sigma_ego = regions.region_to_ego(means, sigmas, origin, frame["yaw"])
    out = np.zeros((len(target_mean), mask.shape[1], 5), np.float32)
    out[:, :, 1:4] = target_mean[:, None]
    out[:, :, 4] = target_sigma[:, None]
    out[:n, :, 0] = np.where(mask, weights, 0.0)
    out[:n, :, 1:4] = np.where(mask[..., None], mean_ego, out[:n, :, 1:4])
    out[:n, :, 4] = np.where(mask, sigma_ego, out[:n, :, 4])
    return out


def _task_table(plan, max_modes: int, with_headings: bool = False) -> dict:
    """tasks.json: the plan's table with "num_modes" (after num_targets) and every task's
    world-frame "modes" (and, `with_headings`, its and their world-frame "heading")."""
    scene_tasks = [t for scene in plan.scenes for t in scene["tasks"]]
    keys = ("weight", "mean", "sigma") + (("heading",) if with_headings else ())
    tasks = [
        dict(
            entry,
            **({"heading": task["heading"]} if with_headings else {}),
            modes=[{k: m[k] for k in keys} for m in task_modes(task)],
        )
        for entry, task in zip(plan.table["tasks"], scene_tasks, strict=True)
    ]
    table = {}
    for key, value in plan.table.items():
        table[key] = tasks if key == "tasks" else value
        if key == "num_targets":
            table["num_modes"] = max_modes
    return table


# ----------------------------------------------------------------------------
# Entry points.
# ----------------------------------------------------------------------------


@contextlib.contextmanager
def _without_absl_warning(prefix: str):
    """Drops absl log records whose message starts with `prefix` (TFDS logs through absl)."""

    def keep(record: pylogging.LogRecord) -> bool:
        return not str(record.msg).startswith(prefix)

    logger = logging.get_absl_logger()
    logger.addFilter(keep)
    try:
        yield
    finally:
        logger.removeFilter(keep)


def _prepare(b: SlapScenes) -> None:
    # Nothing is downloaded, but TFDS would leave an empty downloads/ folder.
    with tempfile.TemporaryDirectory(prefix="slap-tfds-downloads-") as downloads:
        b.download_and_prepare(download_dir=downloads)


def build(
    data_dir,
    out=None,
    *,
    seed: int = 0,
    seen_fraction: float = DEFAULT_SEEN_FRACTION,
    heldout_fraction: float = DEFAULT_HELDOUT_FRACTION,
    max_modes: int = regions.MAX_MODES,
    overwrite: bool = False,
) -> pathlib.Path:
    """Builds the dataset of `data_dir/scenes/`; returns its folder.

    `data_dir` may be a sequence of folders: the union of their scenes (a take
    in two of them is a SceneError naming both); then `out` is required. The
    folder is `out/slap_scenes/<config>/<version>`; `out` defaults to
    `data_dir/tfds`. An existing dataset with the same config is an error
    unless `overwrite`; then the new one is built beside it and swapped in, so
    a failed rebuild leaves the old one intact (TFDS itself would delete it
    first). A failed build leaves no new file or folder under `out`. Raises
    SceneError for bad scenes, FileExistsError, NotADirectoryError for an
    `out` that is a file, or ValueError for bad split parameters.
    """
    if not isinstance(data_dir, (str, os.PathLike)):
        data_dir = [os.fspath(d) for d in data_dir]
        if len(data_dir) == 1:
            data_dir = data_dir[0]
        elif not data_dir:
            raise ValueError("no DATA_DIR given")
        elif out is None:
            raise ValueError(
                f"{len(data_dir)} DATA_DIRs given: pass the TFDS folder to write (--out)"
            )
    out_dir = pathlib.Path(out) if out is not None else pathlib.Path(data_dir) / "tfds"
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"{out_dir}: not a folder (the TFDS output folder)")
    kwargs = dict(
        scenes_dir=data_dir,
        seed=seed,
        seen_fraction=seen_fraction,
        heldout_fraction=heldout_fraction,
        max_modes=max_modes,
    )
    first = SlapScenes(data_dir=out_dir, **kwargs)
    path = pathlib.Path(os.fspath(first.data_path))
    if not (path / DATASET_INFO).exists():
        # TFDS removes its own unfinished folder on failure but not the folders
        # above it (slap_scenes/<config>/, maybe out itself): those go too.
        created = missing_folders(path)
        try:
            _prepare(first)
        except BaseException:
            if created:
                shutil.rmtree(created[-1], ignore_errors=True)
            raise
        return path
    if not overwrite:
        raise FileExistsError(
            f"{path}: a dataset is already there; pass overwrite=True (--overwrite) to rebuild it"
        )
    # A hidden staging root: readers looking for datasets under out_dir skip it.
    staging = pathlib.Path(tempfile.mkdtemp(prefix=".rebuild-", dir=out_dir))
    try:
        fresh = SlapScenes(data_dir=staging, **kwargs)
        _prepare(fresh)
        old = path.with_name(path.name + ".replaced")
        shutil.rmtree(old, ignore_errors=True)
        path.rename(old)
        pathlib.Path(os.fspath(fresh.data_path)).rename(path)
        shutil.rmtree(old)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return path


def summary_line(path) -> str:
    """What `build` wrote into the dataset folder `path`, in one line (the command prints it)."""
    path = pathlib.Path(path)
    table = json.loads((path / TASK_TABLE).read_text())
    info = json.loads((path / DATASET_INFO).read_text())
    num = sum(int(sum(int(n) for n in s.get("shardLengths", []))) for s in info.get("splits", []))
    heldout = sum(0 if t["heldout_frames"] is None else 1 for t in table["takes"])
    return (
        f"wrote {path}: {num} examples, {len(table['kitchens'])} kitchens, "
        f"{len(table['takes'])} takes ({heldout} with a held-out block), "
        f"{len(table['tasks'])} tasks, T={table['num_targets']}"
        + (f", K={table['num_modes']}" if "num_modes" in table else "")
    )


def main(argv: Sequence[str] | None = None) -> int:
    """`build` subcommand; argv excludes the program name (a leading 'build' is allowed)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["build"]:
        argv = argv[1:]
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline build",
        description="Build the TFDS dataset from prepared scenes.",
    )
    parser.add_argument(
        "--data",
        required=True,
        nargs="+",
        action="extend",
        metavar="DATA_DIR",
        help="DATA_DIR holding scenes/ from prepare; several: the union of their scenes",
    )
    parser.add_argument(
        "--out", default=None, help="TFDS data dir (default: DATA_DIR/tfds, for one DATA_DIR)"
    )
    parser.add_argument("--seed", type=int, default=0, help="split seed")
    parser.add_argument("--seen-fraction", type=float, default=DEFAULT_SEEN_FRACTION)
    parser.add_argument("--heldout-fraction", type=float, default=DEFAULT_HELDOUT_FRACTION)
    parser.add_argument(
        "--max-modes",
        type=int,
        default=regions.MAX_MODES,
        metavar="K",
        help="mode slots per task in target_modes (default %(default)s); at least the "
        "scenes' largest number of modes per task (prepare --max-modes)",
    )
    parser.add_argument("--overwrite", action="store_true", help="rebuild an existing dataset")
    args = parser.parse_args(argv)
    # TFDS's progress bars only on a terminal: piped stderr keeps just the lines.
    tfds.display_progress_bar(sys.stderr.isatty())
    try:
        path = build(
            args.data[0] if len(args.data) == 1 else args.data,
            args.out,
            seed=args.seed,
            seen_fraction=args.seen_fraction,
            heldout_fraction=args.heldout_fraction,
            max_modes=args.max_modes,
            overwrite=args.overwrite,
        )
    except SceneError as e:
        for line in e.problems:
            print(f"error: {line}", file=sys.stderr)
        print(f"build failed: {len(e.problems)} problem(s); nothing written", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:  # OSError names its file (permissions, disk full)
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(summary_line(path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
