"""A prepared scene: `DATA_DIR/scenes/<take_name>/` = `scene.json` + `frames/`.

`python -m data_pipeline prepare` writes scenes (`data_pipeline.prepare`) and
`python -m data_pipeline build` reads them (`load_scenes`, here). One scene is
one take; its frames are `frames/<index:06d>.jpg`, square JPEGs of side
`image_size`.

scene.json (every position in the world frame, metres, +z up):

  take_name, take_uid      str
  kitchen                  str "<university_name>/<physical_setting_uid>"
  university, physical_setting_uid   str, the two parts of `kitchen`
  scenario                 str, takes.json `task_name` (e.g. "Cooking Noodles")
  fps                      float, the video container's frame rate
  pose_source              "T_world_device@T_device_rgb" (RGB camera, from
                           online_calibration.jsonl) or "T_world_device"
                           (no calibration: the device frame is used)
  image_size               int, side of the square JPEGs
  aria_id                  str, the ego camera id (e.g. "aria01")
  source                   {video, trajectory, calibration, timesync}: the
                           input files, relative to --root (calibration may be null)
  frames                   kept frames (the still ones, or with `prepare --images
                           all` every frame with a pose), by index:
      index                int, video frame index
      time_s               float, index / fps (the keystep time base)
      file                 str, "frames/<index:06d>.jpg" relative to the scene
      position             [x, y, z] camera centre
      yaw                  float rad, the egocentric frame's heading
                           (`slapjax.geometry.ego_frame`)
      speed                float m/s, device speed
      still                bool, speed < velocity_threshold (only in scenes
                           prepared with --images all; absent: the frame is still)
      rendered             true for a view rendered by `python -m data_pipeline
                           robot-views` (synthetic kitchens only; absent in
                           prepared frames): still false, task null, its index
                           above every video frame's, never held out
      task                 str id of the task whose segment covers the frame
                           (several: the segment that starts first), or null
  tasks                    kept tasks, by first segment start:
      id                   str(step_unique_id)
      description          str, the keystep name
      rephrasings          [str]
      mean                 [x, y, z] region mean
      sigma                float m, region sigma on the ground plane
      heading              {mean, kappa}: which way the person faces doing the
                           task, a von Mises fitted to the yaw of the region's
                           still frames (`slapjax.headings.fit`): mean a world
                           yaw in (-pi, pi] rad, kappa >= 0 its concentration
                           (optional: scenes prepared before it lack it)
      frames               [int] video frame `index` values of the kept frames
                           inside the task's segments (a frame may be in
                           several tasks)
      num_still_frames     int, still frames the region was fitted to
      segments             [[start_s, end_s], ...] clipped to the video
      modes                the places the task is done in, by decreasing
                           weight (`slapjax.regions.fit_modes`; optional:
                           older scenes lack it, and then the task's one
                           region is its one mode):
          weight           float > 0, the mode's share of the still frames
                           (the weights sum to 1)
          mean             [x, y, z] the mode's region mean
          sigma            float m > 0, its ground-plane sigma
          heading          {mean, kappa} as the task's, fitted to the mode's
                           still frames (present exactly when the task's is)
          segments         [[start_s, end_s], ...] the task's segments whose
                           still frames formed the mode
  dropped_tasks            [{id, description, reason, num_still_frames}]
  stats                    counts: video_frames, timesync_frames, frames
                           (= the smaller two), frames_without_pose,
                           still_frames, kept_frames, frame_stride,
                           velocity_threshold, min_still_frames, and
                           images ("all"; only in scenes prepared with --images all),
                           rendered_frames (only after robot-views)
  robot_views              how robot-views rendered the `rendered` frames (only then)

What the builder needs is checked (`check_scene`): the fields take_name,
take_uid, kitchen, image_size, frames and tasks; per frame index, file (a
path inside the scene folder), position and yaw (and still, when present, a
bool; rendered, when present, true, with still false and an index above
every other frame's); per task id, description,
mean and sigma (rephrasings, heading and modes optional; modes and
headings, when present, as above). Every other field is informative.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from collections.abc import Sequence

from absl import logging

SCENES_DIR = "scenes"
SCENE_FILE = "scene.json"
# The two values of `pose_source`.
POSE_RGB = "T_world_device@T_device_rgb"
POSE_DEVICE = "T_world_device"


class SceneError(ValueError):
    """A prepared scene is missing, unreadable or malformed (one line per problem)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


def missing_folders(path) -> list[pathlib.Path]:
    """`path` and its parents that do not exist yet, deepest first.

    prepare and build note them before writing, to remove them if they fail.
    """
    path, out = pathlib.Path(path), []
    while not path.exists() and path != path.parent:
        out.append(path)
        path = path.parent
    return out


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_scene(scene, path: pathlib.Path) -> list[str]:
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

    def entries(field, required):
        """(where, entry) for each entry of list `field` that is an object with `required`."""
        items = scene[field]
        if not isinstance(items, list):
            problems.append(f"{path}: field {field!r} must be a list")
            return
        for i, entry in enumerate(items):
            where = f"{field}[{i}]"
            if not isinstance(entry, dict):
                problems.append(f"{path}: {where} must be an object")
                continue
            missing = [key for key in required if key not in entry]
            if missing:
                problems.append(f"{path}: {where} is missing {', '.join(missing)}")
                continue
            yield where, entry

    seen_index = set()
    for where, f in entries("frames", ("index", "file", "position", "yaw")):
        if not isinstance(f["index"], int) or isinstance(f["index"], bool) or f["index"] < 0:
            problems.append(
                f"{path}: {where}.index must be a non-negative integer, got {f['index']!r}"
            )
        elif f["index"] in seen_index:
            problems.append(f"{path}: {where}.index {f['index']} appears twice")
        else:
            seen_index.add(f["index"])
        file = f["file"]
        # Inside the scene folder: an absolute path or ".." would read another scene's image.
        if (
            not isinstance(file, str)
            or not file
            or pathlib.PurePath(file).is_absolute()
            or ".." in pathlib.PurePath(file).parts
        ):
            problems.append(
                f"{path}: {where}.file must be a path inside the scene folder, got {file!r}"
            )
        check_vec(f"{where}.position", f["position"])
        if not _is_number(f["yaw"]):
            problems.append(f"{path}: {where}.yaw must be a finite number, got {f['yaw']!r}")
        if "still" in f and not isinstance(f["still"], bool):
            problems.append(f"{path}: {where}.still must be true or false, got {f['still']!r}")
        if "rendered" in f and (f["rendered"] is not True or f.get("still") is not False):
            problems.append(
                f"{path}: {where}.rendered must be true, with still false, got rendered="
                f"{f['rendered']!r}, still={f.get('still')!r}"
            )
        if f.get("task") is not None and not isinstance(f["task"], str):
            problems.append(
                f"{path}: {where}.task must be a task id string or null, got {f['task']!r}"
            )

    problems.extend(_check_rendered_last(scene["frames"], path))
    ids = set()
    for where, t in entries("tasks", ("id", "description", "mean", "sigma")):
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
        if "heading" in t:
            problems.extend(check_heading(t["heading"], f"{path}: {where}.heading"))
        if "modes" in t:
            problems.extend(check_modes(t["modes"], f"{path}: {where}.modes"))
            # A task's modes have headings exactly when it has one (prepare fits both).
            if isinstance(t["modes"], list):
                odd = [
                    k
                    for k, m in enumerate(t["modes"])
                    if isinstance(m, dict) and ("heading" in m) != ("heading" in t)
                ]
                if odd:
                    problems.append(
                        f"{path}: {where}.modes[{odd[0]}].heading: "
                        + ("missing, but the task has a heading" if "heading" in t
                           else "present, but the task has no heading")
                    )  # fmt: skip
    return problems


def check_heading(heading, where: str) -> list[str]:
    """Problems with one `heading` object ({mean, kappa}), each starting with `where`."""
    if not isinstance(heading, dict) or set(heading) != {"mean", "kappa"}:
        return [f"{where} must be an object {{mean, kappa}}, got {heading!r}"]
    problems = []
    mean, kappa = heading["mean"], heading["kappa"]
    # Wrapped to (-pi, pi]; a little slack for a float written by another program.
    if not (_is_number(mean) and -math.pi - 1e-9 <= mean <= math.pi + 1e-9):
        problems.append(f"{where}.mean must be a yaw in (-pi, pi] radians, got {mean!r}")
    if not (_is_number(kappa) and kappa >= 0):
        problems.append(f"{where}.kappa must be a finite number >= 0, got {kappa!r}")
    return problems


def _check_rendered_last(frames, path) -> list[str]:
    """Rendered frames must follow every video frame in index order: the held-out block is
    drawn over the video frames, the first ones (`data_pipeline.splits`)."""
    if not isinstance(frames, list):
        return []
    index = [
        (f["index"], f.get("rendered") is True)
        for f in frames
        if isinstance(f, dict) and isinstance(f.get("index"), int)
    ]
    video = [i for i, rendered in index if not rendered]
    rendered = [i for i, r in index if r]
    if video and rendered and min(rendered) <= max(video):
        return [
            f"{path}: a rendered frame's index {min(rendered)} is not above every video "
            f"frame's (largest {max(video)})"
        ]
    return []


def frame_still(frame: dict) -> bool:
    """Whether a checked frame is still: its `still`, or True (a scene of still frames only)."""
    return bool(frame.get("still", True))


def task_modes(task: dict) -> list[dict]:
    """A checked task's modes, [{weight, mean, sigma, ...}]: its `modes`, or (an older scene
    without them) its one region (and heading) as the one mode, of weight 1."""
    if "modes" in task:
        return task["modes"]
    mode = {"weight": 1.0, "mean": task["mean"], "sigma": task["sigma"], "segments": []}
    return [dict(mode, heading=task["heading"]) if "heading" in task else mode]


# How far a scene's mode weights may sum from 1.
_WEIGHT_SUM_TOL = 1e-6


def check_modes(modes, where: str) -> list[str]:
    """Problems with one task's `modes` list, each starting with `where` (file and field)."""
    if not isinstance(modes, list) or not modes:
        return [f"{where} must be a non-empty list of modes, got {modes!r}"]
    problems, total = [], 0.0
    for k, mode in enumerate(modes):
        at = f"{where}[{k}]"
        if not isinstance(mode, dict):
            problems.append(f"{at} must be an object")
            continue
        missing = [key for key in ("weight", "mean", "sigma") if key not in mode]
        if missing:
            problems.append(f"{at} is missing {', '.join(missing)}")
            continue
        w, mean, sigma = mode["weight"], mode["mean"], mode["sigma"]
        if _is_number(w) and w > 0:
            total += w
        else:
            problems.append(f"{at}.weight must be a positive finite number, got {w!r}")
        if not (isinstance(mean, list) and len(mean) == 3 and all(_is_number(x) for x in mean)):
            problems.append(f"{at}.mean must be 3 finite numbers, got {mean!r}")
        if not (_is_number(sigma) and sigma > 0):
            problems.append(f"{at}.sigma must be a positive finite number, got {sigma!r}")
        segments = mode.get("segments", [])
        if not (
            isinstance(segments, list)
            and all(
                isinstance(g, list) and len(g) == 2 and all(_is_number(x) for x in g)
                for g in segments
            )
        ):
            problems.append(f"{at}.segments must be a list of [start_s, end_s], got {segments!r}")
        if "heading" in mode:
            problems.extend(check_heading(mode["heading"], f"{at}.heading"))
    if not problems and abs(total - 1.0) > _WEIGHT_SUM_TOL:
        problems.append(f"{where}: the weights sum to {total!r}, not 1 (within 1e-6)")
    return problems


def load_scenes(data_dir) -> list[dict]:
    """All scenes under `data_dir/scenes/`, checked, sorted by take name.

    `data_dir` may also be a sequence of folders (the shards of `prepare
    --shard`): then the union of their scenes, sorted by take name as if one
    folder held them all; a take in two of them is a problem naming both.
    Each scene dict gets `_dir`, its folder. Raises SceneError listing every
    problem found (all scenes are checked before failing, so one run reports
    them all).
    """
    several = not isinstance(data_dir, (str, os.PathLike))
    roots = [pathlib.Path(d) / SCENES_DIR for d in (data_dir if several else [data_dir])]
    scenes, problems = [], []
    where: dict[str, pathlib.Path] = {}  # take name -> the scenes folder it came from
    for root in roots:
        found, bad = _read_scenes(root)
        problems.extend(bad)
        for scene in found:
            first = where.setdefault(scene["take_name"], root)
            if first != root:
                problems.append(
                    f"{scene['take_name']}: prepared in both {first} and {root}; "
                    "build each take from one folder"
                )
            else:
                scenes.append(scene)
    scenes.sort(key=lambda s: s["take_name"])
    sizes = {s["image_size"] for s in scenes}
    if len(sizes) > 1:
        by_size = {
            size: [s["take_name"] for s in scenes if s["image_size"] == size] for size in sizes
        }
        problems.append(
            f"{', '.join(map(str, roots))}: scenes have different image_size values {by_size}; "
            "prepare them all at one size"
        )
    if problems:
        raise SceneError(problems)
    return scenes


def _read_scenes(root: pathlib.Path) -> tuple[list[dict], list[str]]:
    """(the checked scenes of one scenes/ folder, by take name; its problems)."""
    if not root.is_dir():
        return [], [
            f"{root}: no such folder (expected prepared scenes from "
            "`python -m data_pipeline prepare`)"
        ]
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
        found = check_scene(scene, path)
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
    if not scenes and not problems:
        problems.append(f"{root}: no prepared scenes found")
    return scenes, problems
