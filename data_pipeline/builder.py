"""TFDS dataset of pre-rectified SLAP examples, built from prepared scenes.

    python -m data_pipeline build --data DATA_DIR [--seed 0] [--out TFDS_DIR]

reads `DATA_DIR/scenes/<take_name>/scene.json` (+ `frames/`, see
`data_pipeline.prepare`) and writes an `array_record` TFDS dataset to
`TFDS_DIR/slap_scenes/<config>/<version>/` (default TFDS_DIR: DATA_DIR/tfds),
with no TensorFlow involved: images go in as the prepared JPEG bytes, and
reading is through `tfds.builder_from_directory(...).as_data_source()` (see
`slapjax.input_pipeline`).

One example per kept image, holding every task of its take as a target already
moved into that image's egocentric frame (../shared/DESIGN.md, "Pairs"):

  image          uint8 [S, S, 3]  JPEG as prepared (S = the scenes' image_size)
  kitchen        str              "<university>/<physical_setting_uid>"
  kitchen_index  int32            index into tasks.json "kitchens"
  take_name      str
  take_index     int32            index into tasks.json "takes"
  frame_index    int32            video frame index within the take
  position       float32 [3]      camera centre, world frame
  yaw            float32          egocentric frame's yaw (rad)
  heldout        bool             in the take's held-out consecutive block
  target_mean    float32 [T, 3]   task region means in this image's ego frame
  target_sigma   float32 [T]      task region sigmas (a yaw + shift keeps them)
  task_index     int32 [T]        global index into tasks.json "tasks"
  task_seen      bool [T]         task is in the take's seen split
  task_mask      bool [T]         real target (False: padding)
  active_target  int32            target slot of the task being done in this
                                  image, -1 if none

T is the largest number of tasks of any take; padded slots have mean 0,
sigma 1 (a harmless finite value), task_index -1 and both flags False. The
one split, `train`, holds every example; the trainer selects by the flags.

Splits are deterministic given the seed and independent between takes (each
take draws from its own stream keyed by its name), so adding a take leaves
the others' splits unchanged:
  * tasks: round(seen_fraction * n) of a take's n tasks are seen, chosen at
    random; the rest are unseen.
  * images: the take's kept images, ordered by frame index, lose one
    consecutive block of round(heldout_fraction * n) images (at least one when
    the fraction is positive and the take has two or more), starting at a
    random position.

`tasks.json`, written inside the dataset folder (so it appears with the
dataset, atomically), is the side table of task texts: {"kitchens": [...],
"takes": [{index, take_name, take_uid, kitchen, kitchen_index, scenario,
pose_source, num_images, heldout_frames: [first, last] frame indices or null,
tasks: [global task indices]}], "tasks": [{index, take_name, take_index,
kitchen, task_id, description, rephrasings, seen, mean (world), sigma}],
plus the split parameters and T ("num_targets"). The split parameters are
also in the dataset's metadata (metadata.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import os
import pathlib
import shutil
import sys
import tempfile
import zlib
from collections.abc import Sequence

import numpy as np
import tensorflow_datasets as tfds
from absl import logging
from etils import epath
from PIL import Image

from slapjax import regions

DATASET_NAME = "slap_scenes"
TASK_TABLE = "tasks.json"
SCENE_FILE = "scene.json"

# Values of a padded target slot: finite, so that a masked loss can never
# produce NaN through 0 * inf.
_PAD_SIGMA = 1.0


class SceneError(ValueError):
    """A prepared scene is missing, unreadable or malformed (one line per problem)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


# ----------------------------------------------------------------------------
# Reading and checking prepared scenes.
# ----------------------------------------------------------------------------


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_scene(scene, path: pathlib.Path) -> list[str]:
    """Problems with one scene.json dict, each naming the file and field."""
    if not isinstance(scene, dict):
        return [f"{path}: expected a JSON object, got {type(scene).__name__}"]
    problems = []
    for key in ("take_name", "take_uid", "kitchen", "image_size", "frames", "tasks"):
        if key not in scene:
            problems.append(f"{path}: missing field {key!r}")
    if problems:
        return problems
    for key in ("take_name", "kitchen"):
        if not isinstance(scene[key], str) or not scene[key]:
            problems.append(f"{path}: field {key!r} must be a non-empty string, got {scene[key]!r}")
    if scene["take_name"] != path.parent.name:
        problems.append(
            f"{path}: take_name {scene['take_name']!r} differs from its folder {path.parent.name!r}"
        )
    size = scene["image_size"]
    if not isinstance(size, int) or isinstance(size, bool) or size <= 0:
        problems.append(f"{path}: field 'image_size' must be a positive integer, got {size!r}")

    def check_vec(where, v):
        if not (isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)):
            problems.append(f"{path}: {where} must be 3 finite numbers, got {v!r}")

    frames = scene["frames"]
    if not isinstance(frames, list):
        problems.append(f"{path}: field 'frames' must be a list")
        frames = []
    seen_index = set()
    for i, f in enumerate(frames):
        where = f"frames[{i}]"
        if not isinstance(f, dict):
            problems.append(f"{path}: {where} must be an object")
            continue
        missing = [k for k in ("index", "file", "position", "yaw") if k not in f]
        if missing:
            problems.append(f"{path}: {where} is missing {', '.join(missing)}")
            continue
        if not isinstance(f["index"], int) or isinstance(f["index"], bool) or f["index"] < 0:
            problems.append(
                f"{path}: {where}.index must be a non-negative integer, got {f['index']!r}"
            )
        elif f["index"] in seen_index:
            problems.append(f"{path}: {where}.index {f['index']} appears twice")
        else:
            seen_index.add(f["index"])
        if not isinstance(f["file"], str) or not f["file"]:
            problems.append(f"{path}: {where}.file must be a relative path, got {f['file']!r}")
        check_vec(f"{where}.position", f["position"])
        if not _is_number(f["yaw"]):
            problems.append(f"{path}: {where}.yaw must be a finite number, got {f['yaw']!r}")
        if f.get("task") is not None and not isinstance(f["task"], str):
            problems.append(
                f"{path}: {where}.task must be a task id string or null, got {f['task']!r}"
            )

    tasks = scene["tasks"]
    if not isinstance(tasks, list):
        problems.append(f"{path}: field 'tasks' must be a list")
        tasks = []
    ids = set()
    for k, t in enumerate(tasks):
        where = f"tasks[{k}]"
        if not isinstance(t, dict):
            problems.append(f"{path}: {where} must be an object")
            continue
        missing = [key for key in ("id", "description", "mean", "sigma") if key not in t]
        if missing:
            problems.append(f"{path}: {where} is missing {', '.join(missing)}")
            continue
        if not isinstance(t["id"], str) or not t["id"]:
            problems.append(f"{path}: {where}.id must be a non-empty string, got {t['id']!r}")
        elif t["id"] in ids:
            problems.append(f"{path}: {where}.id {t['id']!r} appears twice")
        ids.add(t["id"])
        if not isinstance(t["description"], str):
            problems.append(f"{path}: {where}.description must be a string")
        reph = t.get("rephrasings", [])
        if not (isinstance(reph, list) and all(isinstance(r, str) for r in reph)):
            problems.append(f"{path}: {where}.rephrasings must be a list of strings")
        check_vec(f"{where}.mean", t["mean"])
        if not (_is_number(t["sigma"]) and t["sigma"] > 0):
            problems.append(
                f"{path}: {where}.sigma must be a positive finite number, got {t['sigma']!r}"
            )
    return problems


def load_scenes(data_dir) -> list[dict]:
    """All scenes under `data_dir/scenes/`, checked, sorted by take name.

    Raises SceneError listing every problem found (all scenes are checked before
    failing, so one run reports them all).
    """
    root = pathlib.Path(data_dir) / "scenes"
    if not root.is_dir():
        raise SceneError(
            [
                f"{root}: no such folder (expected prepared scenes from "
                "`python -m data_pipeline prepare`)"
            ]
        )
    scenes, problems = [], []
    # Dot-folders are prepare's temporaries (".<take>.*.tmp", ".<take>.old-*").
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        path = folder / SCENE_FILE
        if not path.is_file():
            # A folder left without scene.json is prepare's temporary; skip it quietly.
            logging.warning("%s: no %s, skipped", folder, SCENE_FILE)
            continue
        try:
            scene = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            problems.append(f"{path}: unreadable: {e}")
            continue
        found = _check_scene(scene, path)
        if found:
            problems.extend(found)
            continue
        missing = [f["file"] for f in scene["frames"] if not (folder / f["file"]).is_file()]
        if missing:
            problems.append(
                f"{path}: {len(missing)} frame file(s) missing, e.g. {folder / missing[0]}"
            )
            continue
        scene = dict(scene, frames=sorted(scene["frames"], key=lambda f: f["index"]))
        scene["_dir"] = folder
        scenes.append(scene)
    sizes = {s["image_size"] for s in scenes}
    if len(sizes) > 1:
        by_size = {
            size: [s["take_name"] for s in scenes if s["image_size"] == size] for size in sizes
        }
        problems.append(
            f"{root}: scenes have different image_size values {by_size}; "
            "prepare them all at one size"
        )
    if problems:
        raise SceneError(problems)
    if not scenes:
        raise SceneError([f"{root}: no prepared scenes found"])
    return scenes


# ----------------------------------------------------------------------------
# Seeded splits.
# ----------------------------------------------------------------------------


def _take_rng(seed: int, take_name: str, stream: int) -> np.random.Generator:
    # crc32 rather than hash(): str hashes are salted per process.
    return np.random.default_rng([seed, zlib.crc32(take_name.encode()), stream])


def seen_tasks(num_tasks: int, take_name: str, seed: int, seen_fraction: float) -> np.ndarray:
    """bool [num_tasks]: which of a take's tasks are seen (round(f * n) of them)."""
    num_seen = int(round(seen_fraction * num_tasks))
    order = _take_rng(seed, take_name, 0).permutation(num_tasks)
    seen = np.zeros(num_tasks, bool)
    seen[order[:num_seen]] = True
    return seen


def heldout_block(
    num_images: int, take_name: str, seed: int, heldout_fraction: float
) -> tuple[int, int]:
    """[start, stop) positions of a take's held-out images in frame order."""
    size = int(round(heldout_fraction * num_images))
    if heldout_fraction > 0 and num_images >= 2:
        size = max(size, 1)
    size = min(size, num_images)
    start = int(_take_rng(seed, take_name, 1).integers(0, num_images - size + 1))
    return start, start + size


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything decided before writing: indices, splits and the task table."""

    scenes: list
    kitchens: list[str]
    num_targets: int
    image_size: int
    table: dict
    # Per take (aligned with `scenes`): global task indices, seen flags, block.
    task_indices: list
    seen: list
    blocks: list


def make_plan(
    scenes: list[dict], *, seed: int, seen_fraction: float, heldout_fraction: float
) -> Plan:
    kept = []
    for s in scenes:
        if not s["tasks"] or not s["frames"]:
            # An image with no targets, or a take with no images, trains nothing.
            logging.warning(
                "take %s has %d tasks and %d frames: left out",
                s["take_name"],
                len(s["tasks"]),
                len(s["frames"]),
            )
            continue
        kept.append(s)
    if not kept:
        raise SceneError(["no prepared scene has both frames and tasks"])
    kitchens = sorted({s["kitchen"] for s in kept})
    takes, tasks, task_indices, seen_all, blocks = [], [], [], [], []
    for take_index, s in enumerate(kept):
        seen = seen_tasks(len(s["tasks"]), s["take_name"], seed, seen_fraction)
        start, stop = heldout_block(len(s["frames"]), s["take_name"], seed, heldout_fraction)
        indices = list(range(len(tasks), len(tasks) + len(s["tasks"])))
        for k, t in enumerate(s["tasks"]):
            tasks.append(
                {
                    "index": indices[k],
                    "take_name": s["take_name"],
                    "take_index": take_index,
                    "kitchen": s["kitchen"],
                    "task_id": t["id"],
                    "description": t["description"],
                    "rephrasings": list(t.get("rephrasings", [])),
                    "seen": bool(seen[k]),
                    "mean": [float(v) for v in t["mean"]],
                    "sigma": float(t["sigma"]),
                }
            )
        frames = s["frames"]
        takes.append(
            {
                "index": take_index,
                "take_name": s["take_name"],
                "take_uid": s["take_uid"],
                "kitchen": s["kitchen"],
                "kitchen_index": kitchens.index(s["kitchen"]),
                "scenario": s.get("scenario"),
                "pose_source": s.get("pose_source"),
                "num_images": len(frames),
                "heldout_frames": (
                    [frames[start]["index"], frames[stop - 1]["index"]] if stop > start else None
                ),
                "tasks": indices,
            }
        )
        task_indices.append(indices)
        seen_all.append(seen)
        blocks.append((start, stop))
    num_targets = max(len(s["tasks"]) for s in kept)
    table = {
        "dataset": DATASET_NAME,
        "seed": seed,
        "seen_fraction": seen_fraction,
        "heldout_fraction": heldout_fraction,
        "num_targets": num_targets,
        "image_size": kept[0]["image_size"],
        "kitchens": kitchens,
        "takes": takes,
        "tasks": tasks,
    }
    return Plan(
        kept, kitchens, num_targets, kept[0]["image_size"], table, task_indices, seen_all, blocks
    )


def _read_jpeg(path: pathlib.Path, size: int) -> bytes:
    """The JPEG's bytes, after checking that it decodes to a [size, size] RGB image."""
    try:
        data = path.read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            fmt, dims, mode = im.format, im.size, im.mode
            im.load()  # catches truncated files, which the header alone does not
    except (OSError, Image.UnidentifiedImageError) as e:
        raise SceneError([f"{path}: unreadable image: {e}"]) from e
    if fmt != "JPEG" or dims != (size, size) or mode != "RGB":
        raise SceneError(
            [
                f"{path}: expected a {size}x{size} RGB JPEG (scene image_size), "
                f"got {fmt} {dims[0]}x{dims[1]} {mode}"
            ]
        )
    return data


def _config_name(seed: int, seen_fraction: float, heldout_fraction: float) -> str:
    name = f"seed{seed}"
    if (seen_fraction, heldout_fraction) != (0.8, 0.1):

        def pct(x):
            return f"{100 * x:g}".replace(".", "p")

        name += f"_seen{pct(seen_fraction)}_heldout{pct(heldout_fraction)}"
    return name


# ----------------------------------------------------------------------------
# The builder.
# ----------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class SlapConfig(tfds.core.BuilderConfig):
    """Split parameters; they are part of the config name, so builds don't collide."""

    seed: int = 0
    seen_fraction: float = 0.8
    heldout_fraction: float = 0.1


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
        scenes_dir,
        seed: int = 0,
        seen_fraction: float = 0.8,
        heldout_fraction: float = 0.1,
        **kwargs,
    ):
        if not 0.0 <= seen_fraction <= 1.0:
            raise ValueError(f"seen_fraction must be in [0, 1], got {seen_fraction}")
        if not 0.0 <= heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._scenes_dir = pathlib.Path(scenes_dir)
        # The feature shapes (T, S) depend on the scenes, and `_info` runs inside
        # the base constructor, so the plan is made first.
        self._plan = make_plan(
            load_scenes(self._scenes_dir),
            seed=seed,
            seen_fraction=seen_fraction,
            heldout_fraction=heldout_fraction,
        )
        config = SlapConfig(
            name=_config_name(seed, seen_fraction, heldout_fraction),
            description=(
                f"seed={seed}, seen_fraction={seen_fraction}, heldout_fraction={heldout_fraction}"
            ),
            seed=seed,
            seen_fraction=seen_fraction,
            heldout_fraction=heldout_fraction,
        )
        kwargs.setdefault("file_format", "array_record")
        super().__init__(config=config, **kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        T, S = self._plan.num_targets, self._plan.image_size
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
                "target_mean": tfds.features.Tensor(shape=(T, 3), dtype=np.float32),
                "target_sigma": tfds.features.Tensor(shape=(T,), dtype=np.float32),
                "task_index": tfds.features.Tensor(shape=(T,), dtype=np.int32),
                "task_seen": tfds.features.Tensor(shape=(T,), dtype=np.bool_),
                "task_mask": tfds.features.Tensor(shape=(T,), dtype=np.bool_),
                "active_target": tfds.features.Scalar(np.int32),
            }
        )
        metadata = tfds.core.MetadataDict(
            seed=cfg.seed,
            seen_fraction=cfg.seen_fraction,
            heldout_fraction=cfg.heldout_fraction,
            num_targets=T,
            image_size=S,
            num_kitchens=len(self._plan.kitchens),
            num_takes=len(self._plan.scenes),
            num_tasks=len(self._plan.table["tasks"]),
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
        tmp.write_text(json.dumps(self._plan.table, indent=1))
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
                active = frame.get("task")
                if active is not None and active not in slot:
                    # prepare may drop a task (too few still frames) yet keep its label.
                    unknown += 1
                image = _read_jpeg(scene["_dir"] / frame["file"], plan.image_size)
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
                        "target_mean": target_mean,
                        "target_sigma": target_sigma,
                        "task_index": task_index,
                        "task_seen": task_seen,
                        "task_mask": task_mask,
                        "active_target": slot.get(active, -1),
                    },
                )
        if unknown:
            logging.warning(
                "%d frames name an active task that is not among their take's tasks; "
                "their active_target is -1",
                unknown,
            )


# ----------------------------------------------------------------------------
# Entry points.
# ----------------------------------------------------------------------------


def _prepare(b: SlapScenes) -> None:
    # Nothing is downloaded, but TFDS would leave an empty downloads/ folder.
    with tempfile.TemporaryDirectory(prefix="slap-tfds-downloads-") as downloads:
        b.download_and_prepare(download_dir=downloads)


def build(
    scenes_dir,
    out_dir=None,
    *,
    seed: int = 0,
    seen_fraction: float = 0.8,
    heldout_fraction: float = 0.1,
    overwrite: bool = False,
) -> pathlib.Path:
    """Builds the dataset; returns its folder (`out_dir/slap_scenes/<config>/<version>`).

    `out_dir` defaults to `scenes_dir/tfds`. An existing dataset with the same
    config is an error unless `overwrite`; then the new one is built beside it
    and swapped in, so a failed rebuild leaves the old one intact (TFDS itself
    would delete it first).
    """
    out_dir = pathlib.Path(out_dir) if out_dir is not None else pathlib.Path(scenes_dir) / "tfds"
    kwargs = dict(
        scenes_dir=scenes_dir,
        seed=seed,
        seen_fraction=seen_fraction,
        heldout_fraction=heldout_fraction,
    )
    first = SlapScenes(data_dir=out_dir, **kwargs)
    path = pathlib.Path(os.fspath(first.data_path))
    if not (path / "dataset_info.json").exists():
        _prepare(first)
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


def main(argv: Sequence[str] | None = None) -> int:
    """`build` subcommand; argv excludes the program name (a leading 'build' is allowed)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["build"]:
        argv = argv[1:]
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline build",
        description="Build the TFDS dataset from prepared scenes.",
    )
    parser.add_argument("--data", required=True, help="DATA_DIR holding scenes/ from prepare")
    parser.add_argument("--out", default=None, help="TFDS data dir (default: DATA_DIR/tfds)")
    parser.add_argument("--seed", type=int, default=0, help="split seed")
    parser.add_argument("--seen-fraction", type=float, default=0.8)
    parser.add_argument("--heldout-fraction", type=float, default=0.1)
    parser.add_argument("--overwrite", action="store_true", help="rebuild an existing dataset")
    args = parser.parse_args(argv)
    try:
        path = build(
            args.data,
            args.out,
            seed=args.seed,
            seen_fraction=args.seen_fraction,
            heldout_fraction=args.heldout_fraction,
            overwrite=args.overwrite,
        )
    except SceneError as e:
        for line in e.problems:
            print(f"error: {line}", file=sys.stderr)
        print(f"build failed: {len(e.problems)} problem(s); nothing written", file=sys.stderr)
        return 1
    except (FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    table = json.loads((path / TASK_TABLE).read_text())
    info = json.loads((path / "dataset_info.json").read_text())
    num = sum(int(sum(int(n) for n in s.get("shardLengths", []))) for s in info.get("splits", []))
    heldout = sum(0 if t["heldout_frames"] is None else 1 for t in table["takes"])
    print(
        f"wrote {path}: {num} examples, {len(table['kitchens'])} kitchens, "
        f"{len(table['takes'])} takes ({heldout} with a held-out block), "
        f"{len(table['tasks'])} tasks, T={table['num_targets']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
