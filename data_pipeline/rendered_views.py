"""Training views like a robot's: rendered frames added to prepared synthetic scenes.

    python -m data_pipeline robot-views --data DATA_DIR --ground-truth GT --per-take N
        [--seed 0] [--exclude-kitchens synth/1011,synth/1012]
    add_robot_views(data_dir, ground_truth, per_take=N, ...) -> frames added

A demonstration's images are views a person held while working at a station or
walking between them; a robot looks from anywhere on the floor, at any heading.
This step renders such views into the *training* data of the synthetic kitchens,
which can render any pose: for each prepared scene (one take) of a kitchen the
ground truth holds (`synth_ground_truth.json`, the kitchens' renderer input),
`per_take` poses drawn by `slapjax.sim.robot_views.sample_poses` anywhere on the
kitchen's walkable floor (no minimum distance to the stations), any heading, the
camera at the take's head height, pitched within the demonstrators' range, no
roll. Each is rendered at the scene's image size (`render.render_frames`, as the
evaluation's robot views), saved as `frames/r<k:06d>.jpg` and appended to the
scene's `frames[]` like a moving frame:

    {index: RENDERED_INDEX + k, file, position, yaw, still: false, task: null,
     rendered: true}

so the builder pairs it with every task of its take, the target being the task's
region moved into that view's egocentric frame, exactly as for a video frame. The
index lies past every video frame's, and the builder's held-out block is drawn over
the video frames only (`data_pipeline.splits`), so a rendered frame is never held
out and the held-out frames are the same with or without them; Table I's cells,
which read still frames only, never see one. Tasks keep their seen/unseen split:
training reads only the seen tasks' targets, as for any image.

The poses come from a stream of their own, keyed by (TRAIN_STREAM, seed, take
name), never the evaluation's (`robot_views.view_rng(seed, kitchen)`), so no
evaluation pose is a training pose. scene.json records what was done in
`robot_views` ({per_take, seed, stream, height, pitch_range}) and
`stats.rendered_frames`; a second run first removes the scene's rendered frames,
so the result depends only on the arguments. `per_take = 0` changes nothing.

A real-data user has no renderer: this step is for the synthetic kitchens only
(real data would need walking and looking-around footage, `prepare --images all`).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import zlib
from collections.abc import Sequence

import numpy as np
from PIL import Image

from data_pipeline.scene import SCENE_FILE, SceneError, load_scenes
from slapjax import files, geometry

# Rendered frames' indices start here, past any video frame of a synthetic take.
RENDERED_INDEX = 1_000_000
# The first word of the training views' seed: the evaluation's stream has two words.
TRAIN_STREAM = 25
JPEG_QUALITY = 95  # as prepare's frames


def train_rng(seed: int, take_name: str) -> np.random.Generator:
    """The stream of one take's training views (crc32: str hashes are salted per process)."""
    return np.random.default_rng([TRAIN_STREAM, int(seed), zlib.crc32(take_name.encode())])


def is_rendered(frame: dict) -> bool:
    """Whether a scene frame was rendered by this step (`rendered: true`)."""
    return frame.get("rendered") is True


def take_height(truth, kitchen: str, take: str) -> float:
    """The take's head height (m) from the ground truth, else its kitchen's mean."""
    entry = truth.raw["kitchens"].get(kitchen, {}).get("takes", {}).get(take, {})
    return float(entry.get("head_height", truth.heights[kitchen]))


def _kitchens(text) -> set[str]:
    if not text:
        return set()
    if isinstance(text, str):
        text = text.split(",")
    return {k.strip() for k in text if k.strip()}


def add_robot_views(
    data_dir,
    ground_truth: str,
    *,
    per_take: int,
    seed: int = 0,
    exclude_kitchens=(),
    log=print,
) -> int:
    """Renders `per_take` robot views into every prepared scene of `data_dir` (module
    docstring); returns how many frames were added. Scenes of `exclude_kitchens` (a set or a
    comma-separated string) are left as they are.

    Raises ValueError for a bad count, SceneError for scenes whose kitchen or take the ground
    truth lacks (nothing written then).
    """
    if isinstance(per_take, bool) or not isinstance(per_take, int) or per_take < 0:
        raise ValueError(f"--per-take must be a non-negative integer, got {per_take!r}")
    if not per_take:
        return 0
    from slapjax.sim import ground_truth as sim_ground_truth
    from slapjax.sim import render, robot_views

    truth = sim_ground_truth.load(ground_truth)
    excluded = _kitchens(exclude_kitchens)
    scenes = [s for s in load_scenes(data_dir) if s["kitchen"] not in excluded]
    missing = [
        f"{s['_dir'] / SCENE_FILE}: kitchen {s['kitchen']!r} is not in the ground truth "
        f"{truth.path}"
        for s in scenes
        if s["kitchen"] not in truth.kitchens
    ]
    if missing:
        raise SceneError(missing)
    added = 0
    for scene in scenes:
        folder = pathlib.Path(scene["_dir"])
        key, take = scene["kitchen"], scene["take_name"]
        height = take_height(truth, key, take)
        T = robot_views.sample_poses(
            truth.kitchens[key], per_take, train_rng(seed, take), height=height, min_distance=0.0
        )
        images, _ = render.render_frames(truth.kitchens[key], T, scene["image_size"], cull=False)
        origin, yaw = geometry.ego_frame(T)
        # Read the file again: load_scenes sorted the frames and added `_dir`.
        path = folder / SCENE_FILE
        raw = json.loads(path.read_text())
        for f in raw["frames"]:
            if is_rendered(f) and (folder / f["file"]).is_file():
                os.remove(folder / f["file"])
        frames = [f for f in raw["frames"] if not is_rendered(f)]
        for k in range(per_take):
            file = f"frames/r{k:06d}.jpg"
            Image.fromarray(np.asarray(images[k])).save(folder / file, quality=JPEG_QUALITY)
            frames.append(
                {
                    "index": RENDERED_INDEX + k,
                    "file": file,
                    "position": [float(v) for v in origin[k]],
                    "yaw": float(yaw[k]),
                    "still": False,
                    "task": None,
                    "rendered": True,
                }
            )
        raw["frames"] = frames
        raw["robot_views"] = {
            "per_take": per_take,
            "seed": seed,
            "stream": TRAIN_STREAM,
            "height": height,
            "pitch_range": list(robot_views.PITCH_RANGE),
            "ground_truth": os.path.basename(truth.path),
        }
        raw.setdefault("stats", {})["rendered_frames"] = per_take
        files.atomic_write_text(path, json.dumps(raw, indent=1))
        added += per_take
    log(
        f"rendered {added} robot views into {len(scenes)} scenes of {data_dir} "
        f"({per_take} per take, seed {seed}"
        + (f", kitchens {','.join(sorted(excluded))} left out" if excluded else "")
        + ")"
    )
    return added


def main(argv: Sequence[str] | None = None) -> int:
    """`robot-views` subcommand; argv excludes the program name."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["robot-views"]:
        argv = argv[1:]
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline robot-views",
        description="Render robot views (free floor, any heading) into prepared synthetic "
        "scenes as training frames (synthetic kitchens only: needs their renderer).",
    )
    parser.add_argument("--data", required=True, help="DATA_DIR holding scenes/ from prepare")
    parser.add_argument(
        "--ground-truth",
        required=True,
        help="synth_ground_truth.json of the kitchens (or the folder holding it)",
    )
    parser.add_argument("--per-take", type=int, required=True, help="views per take (0: none)")
    parser.add_argument("--seed", type=int, default=0, help="pose seed (default %(default)s)")
    parser.add_argument(
        "--exclude-kitchens", default="", help="comma-separated kitchens to leave as they are"
    )
    args = parser.parse_args(argv)
    try:
        add_robot_views(
            args.data,
            args.ground_truth,
            per_take=args.per_take,
            seed=args.seed,
            exclude_kitchens=args.exclude_kitchens,
        )
    except SceneError as e:
        for line in e.problems:
            print(f"error: {line}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
