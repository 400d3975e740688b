"""Writes small fake prepared scenes for tests and benchmarks.

The layout is what `python -m data_pipeline prepare` writes:
`DATA_DIR/scenes/<take_name>/scene.json` plus `frames/<index:06d>.jpg`. Poses
and task regions are random but seeded; every image is one flat colour derived
from (take, frame), so a test can tell which image came back.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
from PIL import Image

# (take_name, kitchen, number of kept frames, number of tasks). Tasks counts
# differ so that padding to the largest take is exercised; two takes share a
# kitchen.
DEFAULT_TAKES = (
    ("uniA_cook_1_2", "uniA/11", 20, 5),
    ("uniA_cook_1_3", "uniA/11", 12, 2),
    ("uniB_cook_4_1", "uniB/7", 16, 4),
)


def frame_colour(take_name: str, frame_index: int) -> tuple[int, int, int]:
    """The flat RGB colour of a fixture image (well apart, so JPEG keeps them)."""
    h = sum(ord(c) for c in take_name)
    return (40 + (h * 7) % 170, 40 + (frame_index * 37) % 170, 40 + (h + frame_index * 11) % 170)


def make_scene(take_name, kitchen, num_frames, num_tasks, *, rng, image_size, fps=30.0):
    """One scene.json dict (without writing images)."""
    university, setting = kitchen.split("/")
    task_ids = [str(100 + 3 * k) for k in range(num_tasks)]
    frames = []
    index = int(rng.integers(0, 50))
    for i in range(num_frames):
        index += int(rng.integers(1, 20))
        # Frames cycle through the tasks in blocks, with some idle (null) frames.
        block = (i // 3) % (num_tasks + 1)
        task = task_ids[block] if block < num_tasks else None
        frames.append(
            {
                "index": index,
                "time_s": index / fps,
                "file": f"frames/{index:06d}.jpg",
                "position": [float(v) for v in rng.uniform([-3, -3, 1.4], [3, 3, 1.8])],
                "yaw": float(rng.uniform(-np.pi, np.pi)),
                "speed": float(rng.uniform(0, 0.09)),
                "task": task,
            }
        )
    tasks = []
    for k, tid in enumerate(task_ids):
        active = [f["index"] for f in frames if f["task"] == tid]
        tasks.append(
            {
                "id": tid,
                "description": f"do step {k} in {take_name}",
                "rephrasings": [f"perform step {k}", f"step {k}, please"],
                "mean": [float(v) for v in rng.uniform([-3, -3, 1.4], [3, 3, 1.8])],
                "sigma": float(rng.uniform(0.05, 0.5)),
                "frames": active,
                "segments": [[a / fps - 0.5, a / fps + 0.5] for a in active[:1]],
            }
        )
    return {
        "take_name": take_name,
        "take_uid": f"uid-{take_name}",
        "kitchen": kitchen,
        "university": university,
        "physical_setting_uid": setting,
        "scenario": "Cooking",
        "fps": fps,
        "pose_source": "rgb_camera",
        "image_size": image_size,
        "frames": frames,
        "tasks": tasks,
    }


def write_scenes(
    data_dir, takes=DEFAULT_TAKES, *, image_size: int = 32, seed: int = 0, noise: float = 0.0
):
    """Writes scenes under `data_dir/scenes/`; returns {take_name: scene dict}.

    `noise` > 0 adds that much uniform pixel noise (benchmarks: flat images
    compress and decode unrealistically fast).
    """
    rng = np.random.default_rng(seed)
    out = {}
    for take_name, kitchen, num_frames, num_tasks in takes:
        scene = make_scene(
            take_name, kitchen, num_frames, num_tasks, rng=rng, image_size=image_size
        )
        folder = pathlib.Path(data_dir) / "scenes" / take_name
        (folder / "frames").mkdir(parents=True, exist_ok=True)
        for f in scene["frames"]:
            colour = np.array(frame_colour(take_name, f["index"]), np.uint8)
            pixels = np.broadcast_to(colour, (image_size, image_size, 3))
            if noise:
                jitter = rng.uniform(-noise, noise, pixels.shape)
                pixels = np.clip(pixels + jitter, 0, 255).astype(np.uint8)
            Image.fromarray(np.ascontiguousarray(pixels)).save(folder / f["file"], quality=95)
        (folder / "scene.json").write_text(json.dumps(scene, indent=1))
        out[take_name] = scene
    return out
