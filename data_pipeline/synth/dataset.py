"""Generating the synthetic dataset: kitchens -> takes -> the Ego-Exo4D layout.

`generate(out, ...)` draws the kitchens, plans each take (an activity's
keysteps, the person's head motion), renders its frames, builds
`egoexo_writer.TakeSpec`s and writes them with `egoexo_writer.write_dataset`,
then writes `rephrasings.json`, `synth_ground_truth.json` (its schema is in
`slapjax.sim`'s docstring) and `contact_sheet.png`.

Determinism: every random draw comes from `np.random.default_rng([seed, ...])`
streams keyed by kitchen and take, so the same seed gives the same bytes of
takes.json, keystep files, trajectories and ground truth (rendering does not
feed back into any of them).

Clocks. Video frame i is at t_i = i / fps seconds from the take's first frame
and at device time `t0_ns + round(t_i * 1e9)`, with `t0_ns` a per-take
non-zero device clock. The trajectory is sampled at `traj_rate` Hz on the same
clock from 0.3 s before the first frame to 0.3 s after the last, offset by a
few ms so that frames fall between trajectory samples. Keystep segments are in
seconds from the first frame.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

from data_pipeline import egoexo_layout as layout
from data_pipeline import egoexo_writer as writer
from slapjax import files, geometry
from slapjax.sim import language, motion, render, world
from slapjax.sim.ground_truth import FILE as GROUND_TRUTH

CONTACT_SHEET = "contact_sheet.png"
SCHEMA_VERSION = 1
UNIVERSITY = "synth"


def device_rgb_transform() -> np.ndarray:
    """T_device_rgb: the upright RGB camera in Aria's device frame, placed like a real one.

    The device frame is Aria's (x down, y left, z forward for a level head);
    the RGB camera sits a few centimetres from the device origin and looks
    about 7 degrees further down and 2 degrees to the side.
    """
    T_device_rgb = layout.upright_rgb_in_device()
    tilt = geometry.pose_from_mps(np.zeros(3), _quat_about([1.0, 0.0, 0.0], -0.12))
    pan = geometry.pose_from_mps(np.zeros(3), _quat_about([0.0, 1.0, 0.0], 0.035))
    T_device_rgb = T_device_rgb @ tilt @ pan
    T_device_rgb[:3, 3] = [-0.006, 0.052, -0.011]
    return T_device_rgb


def _quat_about(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def take_name(kitchen_index: int, take_index: int) -> str:
    return f"synth_k{kitchen_index:02d}_{take_index}"


def kitchen_key(kitchen_index: int) -> str:
    return f"{UNIVERSITY}/{1001 + kitchen_index}"


def _take_uid(seed, kitchen_index, take_index) -> str:
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"slapjax/synth/{seed}/{kitchen_index}/{take_index}"))


def build_take(kitchen, kitchen_index, take_index, activity, seed, fps, traj_rate, keystep_range):
    """(plan, spec without frames, T_world_rgb of the video frames, steps) for one take.

    The take is number `take_index` of kitchen number `kitchen_index`.
    """
    rng = np.random.default_rng([seed, kitchen_index, take_index, 7])
    kinds = {station.kind for station in kitchen.stations.values()}
    steps = motion.draw_steps(activity, rng, keystep_range, stations=kinds)
    plan = motion.plan_take(kitchen, steps, rng)
    num_frames = int(np.floor(plan.duration * fps))
    t_frames = np.arange(num_frames) / fps
    T_world_rgb = plan.camera_poses(t_frames)
    t0_ns = int(rng.integers(200, 5000)) * 1_000_000_000 + int(rng.integers(0, 1_000_000)) * 1000
    frame_ns = t0_ns + np.round(t_frames * 1e9).astype(np.int64)

    T_device_rgb = device_rgb_transform()
    T_rgb_device = geometry.invert(T_device_rgb)
    period_us = 1e6 / traj_rate
    num_samples = int(np.ceil((plan.duration + 0.6) * traj_rate)) + 1
    sample_offsets_us = np.round(np.arange(num_samples) * period_us)
    traj_us = (t0_ns // 1000 - 300_000 + 4_300 + sample_offsets_us).astype(np.int64)
    t_traj = (traj_us * 1000 - t0_ns) / 1e9
    T_world_device = plan.camera_poses(t_traj) @ T_rgb_device
    # Device-frame velocity by central differences of the device origin.
    half_step = 0.5 / motion.RATE
    p_plus = (plan.camera_poses(t_traj + half_step) @ T_rgb_device)[:, :3, 3]
    p_minus = (plan.camera_poses(t_traj - half_step) @ T_rgb_device)[:, :3, 3]
    v_world = (p_plus - p_minus) / (2 * half_step)
    v_device = np.einsum("nji,nj->ni", T_world_device[:, :3, :3], v_world)

    segments = []
    for start, end, step in plan.segments:
        keystep = step.keystep
        # The annotator's free text varies per instance: one of the rephrasings that fit
        # where it is done (a two-station step's text names this station or none).
        texts = keystep.rephrasings_at(kitchen.stations[step.station].kind)
        text = texts[int(rng.integers(len(texts)))]
        segments.append(
            writer.Segment(
                float(start),
                float(end),
                keystep.unique_id,
                step.step_id,
                keystep.description,
                text,
            )
        )
    scenario = language.ACTIVITIES[activity][0]
    spec = writer.TakeSpec(
        take_name=take_name(kitchen_index, take_index),
        take_uid=_take_uid(seed, kitchen_index, take_index),
        university_name=UNIVERSITY,
        physical_setting_uid=1001 + kitchen_index,
        task_name=scenario,
        frames=np.zeros((0,), np.uint8),
        fps=float(fps),
        frame_device_time_ns=frame_ns,
        traj_time_us=traj_us,
        T_world_device=T_world_device,
        velocity_device=v_device,
        segments=segments,
        T_device_rgb=T_device_rgb,
        split="val" if (take_index == 1 and kitchen_index % 3 == 2) else "train",
    )
    return plan, spec, T_world_rgb, steps


def _take_truth(plan, spec, activity, steps):
    visits = motion.visits_by_keystep(steps)
    return {
        "take_uid": spec.take_uid,
        "activity": activity,
        "scenario": spec.task_name,
        "head_height": round(plan.head_height, 4),
        "duration_s": round(len(spec.frame_device_time_ns) / spec.fps, 4),
        # The station of each keystep's first visit; `modes`: every station it is done at.
        "keysteps": {str(uid): stations[0] for uid, stations in visits.items()},
        "modes": {str(uid): stations for uid, stations in visits.items()},
        "segments": [
            {
                "start": start,
                "end": end,
                "step_unique_id": step.keystep.unique_id,
                "station": step.station,
            }
            for start, end, step in plan.segments
        ],
        "stands": [
            {
                "start": round(start, 3),
                "end": round(end, 3),
                "station": station,
                "spot": [round(float(spot[0]), 4), round(float(spot[1]), 4)],
            }
            for start, end, station, spot in plan.stands
        ],
    }


def _write_json_atomic(path: Path, obj) -> None:
    files.atomic_write_json(path, obj, indent=1)


def ground_truth(kitchens, truths, *, seed, image_size, fps, traj_rate) -> dict:
    camera_K = render.intrinsics(image_size)
    out = {
        "schema_version": SCHEMA_VERSION,
        "seed": seed,
        "image_size": image_size,
        "fps": fps,
        "trajectory_rate_hz": traj_rate,
        "camera": {
            "model": "pinhole",
            "fov_deg": render.FOV_DEG,
            "K": [[round(v, 6) for v in row] for row in camera_K],
            "T_device_rgb": [[round(float(v), 9) for v in row] for row in device_rgb_transform()],
        },
        "keysteps": {
            str(keystep.unique_id): {
                "name": keystep.name,
                "description": keystep.description,
                "kind": keystep.kind,
                "stations": list(keystep.stations),
            }
            for keystep in language.KEYSTEPS
        },
        "kitchens": {},
    }
    for kitchen in kitchens:
        takes = truths.get(kitchen.key, {})
        heads = [t["head_height"] for t in takes.values()]
        kitchen_json = kitchen.to_json(head_z=float(np.mean(heads)) if heads else 1.62)
        kitchen_json["takes"] = takes
        out["kitchens"][kitchen.key] = kitchen_json
    return out


def contact_sheet(rows, path: Path, scale: int = 2) -> None:
    """rows: [(kitchen key, [(label, frame uint8 [H, W, 3])])] -> one PNG."""
    h, w = rows[0][1][0][1].shape[:2]
    cols = max(len(r[1]) for r in rows)
    H, W = h * scale, w * scale
    label_h = 12
    sheet = Image.new("RGB", (cols * W, len(rows) * (H + label_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for row, (key, frames) in enumerate(rows):
        for col, (label, frame) in enumerate(frames):
            y = row * (H + label_h)
            sheet.paste(
                Image.fromarray(frame).resize((W, H), Image.NEAREST), (col * W, y + label_h)
            )
            draw.text((col * W + 2, y), f"{key} {label}"[:32], fill=(0, 0, 0))
    tmp = path.with_name(path.name + ".tmp.png")
    sheet.save(tmp)
    os.replace(tmp, path)


def generate(
    out,
    *,
    kitchens: int = 12,
    takes_per_kitchen: int = 3,
    seed: int = 0,
    image_size: int = 96,
    fps: float = 10.0,
    traj_rate: float = 100.0,
    keystep_range=(6, 12),
    progress: bool = True,
) -> dict:
    """Writes the synthetic dataset under `out`; returns a small summary.

    The summary: {kitchens, takes, frames, keysteps (segments)}; `summary_line`
    words it. Raises ValueError for out-of-range arguments.
    """
    if kitchens < 1 or takes_per_kitchen < 1:
        raise ValueError(
            f"need at least one kitchen and one take, got {kitchens} and {takes_per_kitchen}"
        )
    if image_size < 8 or image_size % 2:
        raise ValueError(f"--image-size must be even and >= 8 (H.264 yuv420p), got {image_size}")
    if fps <= 0 or traj_rate < fps:
        raise ValueError(f"need fps > 0 and trajectory rate >= fps, got {fps} and {traj_rate}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    activities = sorted(language.ACTIVITIES)
    kitchen_list, plans = [], []
    for kitchen_index in range(kitchens):
        kitchen = world.make_kitchen(kitchen_index, np.random.default_rng([seed, kitchen_index]))
        kitchen_list.append(kitchen)
        order = np.random.default_rng([seed, kitchen_index, 99]).permutation(len(activities))
        for take_index in range(takes_per_kitchen):
            activity = activities[int(order[take_index % len(order)])]
            take = build_take(
                kitchen, kitchen_index, take_index, activity, seed, fps, traj_rate, keystep_range
            )
            plans.append((kitchen, take_index, activity, *take))
    total = sum(len(T_world_rgb) for *_, T_world_rgb, _ in plans)
    specs, truths, sheet_rows = [], {}, []
    bar = tqdm(total=total, desc="rendering synthetic takes", unit="frame", disable=not progress)
    for kitchen, take_index, activity, plan, spec, T_world_rgb, steps in plans:
        frames, _ = render.render_frames(kitchen, T_world_rgb, image_size, progress=bar)
        spec.frames = frames
        specs.append(spec)
        truths.setdefault(kitchen.key, {})[spec.take_name] = _take_truth(
            plan, spec, activity, steps
        )
        if take_index == 0 and len(sheet_rows) < 3:
            # One frame from the middle of each of the first stands, then a walking frame.
            picks = []
            for start, end, station, _ in plan.stands[:5]:
                i = min(int((start + end) / 2 * fps), len(frames) - 1)
                picks.append((station, frames[i]))
            walking = min(int(plan.stands[0][0] * fps) - 3, len(frames) - 1)
            picks.append(("walking", frames[walking]))
            sheet_rows.append((kitchen.key, picks))
    bar.close()

    writer.write_dataset(out, specs, language.rephrasings())
    gt = ground_truth(
        kitchen_list, truths, seed=seed, image_size=image_size, fps=fps, traj_rate=traj_rate
    )
    _write_json_atomic(out / GROUND_TRUTH, gt)
    if sheet_rows:
        contact_sheet(sheet_rows, out / CONTACT_SHEET)
    return {
        "kitchens": kitchens,
        "takes": len(specs),
        "frames": total,
        "keysteps": sum(len(s.segments) for s in specs),
    }


def summary_line(summary: dict, out, seconds: float) -> str:
    """The line `python -m data_pipeline synth` prints after `generate`."""
    return (
        f"wrote {summary['takes']} takes ({summary['frames']} frames, "
        f"{summary['keysteps']} keystep segments) in {summary['kitchens']} kitchens "
        f"to {out} in {seconds:.0f} s"
    )
