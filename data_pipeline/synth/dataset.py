"""Generating the synthetic dataset: kitchens -> takes -> the Ego-Exo4D layout.

`generate(out, ...)` draws the kitchens, plans each take (an activity's
keysteps, the person's head motion), renders its frames, builds
`egoexo_layout.TakeSpec`s and writes them with `egoexo_layout.write_dataset`,
then writes `rephrasings.json`, `synth_ground_truth.json` (schema in
`data_pipeline.synth`) and `contact_sheet.png`.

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
from slapjax.sim import language, motion, render, world
from slapjax.sim.ground_truth import FILE as GROUND_TRUTH
from slapjax import files, geometry

CONTACT_SHEET = "contact_sheet.png"
SCHEMA_VERSION = 1
UNIVERSITY = "synth"


def device_rgb_transform() -> np.ndarray:
    """T_device_rgb: the upright RGB camera in Aria's device frame, tilted and offset like a real one.

    The device frame is Aria's (x down, y left, z forward for a level head);
    the RGB camera sits a few centimetres from the device origin and looks
    about 7 degrees further down and 2 degrees to the side.
    """
    T = layout.upright_rgb_in_device()
    tilt = geometry.pose_from_mps(np.zeros(3), _quat_about([1.0, 0.0, 0.0], -0.12))
    pan = geometry.pose_from_mps(np.zeros(3), _quat_about([0.0, 1.0, 0.0], 0.035))
    T = T @ tilt @ pan
    T[:3, 3] = [-0.006, 0.052, -0.011]
    return T


def _quat_about(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def take_name(k: int, j: int) -> str:
    return f"synth_k{k:02d}_{j}"


def kitchen_key(k: int) -> str:
    return f"{UNIVERSITY}/{1001 + k}"


def _take_uid(seed, k, j) -> str:
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"slapjax/synth/{seed}/{k}/{j}"))


def build_take(kitchen, k, j, activity, seed, fps, traj_rate, keystep_range):
    """(plan, spec without frames, T_world_rgb of the video frames) for take j of kitchen k."""
    rng = np.random.default_rng([seed, k, j, 7])
    steps = motion.draw_steps(activity, rng, keystep_range)
    plan = motion.plan_take(kitchen, steps, rng)
    n = int(np.floor(plan.duration * fps))
    t_frames = np.arange(n) / fps
    T_world_rgb = plan.camera_poses(t_frames)
    t0_ns = int(rng.integers(200, 5000)) * 1_000_000_000 + int(rng.integers(0, 1_000_000)) * 1000
    frame_ns = t0_ns + np.round(t_frames * 1e9).astype(np.int64)

    T_device_rgb = device_rgb_transform()
    T_rgb_device = geometry.invert(T_device_rgb)
    period_us = 1e6 / traj_rate
    m = int(np.ceil((plan.duration + 0.6) * traj_rate)) + 1
    traj_us = (t0_ns // 1000 - 300_000 + 4_300 + np.round(np.arange(m) * period_us)).astype(np.int64)
    t_traj = (traj_us * 1000 - t0_ns) / 1e9
    T_world_device = plan.camera_poses(t_traj) @ T_rgb_device
    # Device-frame velocity by central differences of the device origin.
    h = 0.5 / motion.RATE
    p_plus = (plan.camera_poses(t_traj + h) @ T_rgb_device)[:, :3, 3]
    p_minus = (plan.camera_poses(t_traj - h) @ T_rgb_device)[:, :3, 3]
    v_world = (p_plus - p_minus) / (2 * h)
    v_device = np.einsum("nji,nj->ni", T_world_device[:, :3, :3], v_world)

    segments = []
    for start, end, step in plan.segments:
        ks = step.keystep
        # The annotator's free text varies per instance: one of the rephrasings.
        text = ks.rephrasings[int(rng.integers(len(ks.rephrasings)))]
        segments.append(layout.Segment(float(start), float(end), ks.unique_id, step.step_id, ks.description, text))
    scenario = language.ACTIVITIES[activity][0]
    spec = layout.TakeSpec(
        take_name=take_name(k, j), take_uid=_take_uid(seed, k, j), university_name=UNIVERSITY,
        physical_setting_uid=1001 + k, task_name=scenario, frames=np.zeros((0,), np.uint8), fps=float(fps),
        frame_device_time_ns=frame_ns, traj_time_us=traj_us, T_world_device=T_world_device,
        velocity_device=v_device, segments=segments, T_device_rgb=T_device_rgb,
        split="val" if (j == 1 and k % 3 == 2) else "train")
    return plan, spec, T_world_rgb, steps


def _take_truth(plan, spec, activity, steps):
    return {
        "take_uid": spec.take_uid, "activity": activity, "scenario": spec.task_name,
        "head_height": round(plan.head_height, 4), "duration_s": round(len(spec.frame_device_time_ns) / spec.fps, 4),
        "keysteps": {str(s.keystep.unique_id): s.station for s in steps},
        "segments": [{"start": s, "end": e, "step_unique_id": st.keystep.unique_id, "station": st.station}
                     for s, e, st in plan.segments],
        "stands": [{"start": round(a, 3), "end": round(b, 3), "station": name,
                    "spot": [round(float(spot[0]), 4), round(float(spot[1]), 4)]}
                   for a, b, name, spot in plan.stands],
    }


def _write_json_atomic(path: Path, obj) -> None:
    files.atomic_write_json(path, obj, indent=1)


def ground_truth(kitchens, truths, *, seed, image_size, fps, traj_rate) -> dict:
    out = {
        "schema_version": SCHEMA_VERSION, "seed": seed, "image_size": image_size, "fps": fps,
        "trajectory_rate_hz": traj_rate,
        "camera": {"model": "pinhole", "fov_deg": render.FOV_DEG,
                   "K": [[round(v, 6) for v in row] for row in render.intrinsics(image_size)],
                   "T_device_rgb": [[round(float(v), 9) for v in row] for row in device_rgb_transform()]},
        "keysteps": {str(k.unique_id): {"name": k.name, "description": k.description, "kind": k.kind}
                     for k in language.KEYSTEPS},
        "kitchens": {},
    }
    for kit in kitchens:
        takes = truths.get(kit.key, {})
        heads = [t["head_height"] for t in takes.values()]
        d = kit.to_json(head_z=float(np.mean(heads)) if heads else 1.62)
        d["takes"] = takes
        out["kitchens"][kit.key] = d
    return out


def contact_sheet(rows, path: Path, scale: int = 2) -> None:
    """rows: [(kitchen key, [(label, frame uint8 [H, W, 3])])] -> one PNG."""
    h, w = rows[0][1][0][1].shape[:2]
    cols = max(len(r[1]) for r in rows)
    H, W = h * scale, w * scale
    label_h = 12
    sheet = Image.new("RGB", (cols * W, len(rows) * (H + label_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for r, (key, frames) in enumerate(rows):
        for c, (label, frame) in enumerate(frames):
            y = r * (H + label_h)
            sheet.paste(Image.fromarray(frame).resize((W, H), Image.NEAREST), (c * W, y + label_h))
            draw.text((c * W + 2, y), f"{key} {label}"[:32], fill=(0, 0, 0))
    tmp = path.with_name(path.name + ".tmp.png")
    sheet.save(tmp)
    os.replace(tmp, path)


def generate(out, *, kitchens: int = 12, takes_per_kitchen: int = 3, seed: int = 0, image_size: int = 96,
             fps: float = 10.0, traj_rate: float = 100.0, keystep_range=(6, 12), progress: bool = True) -> dict:
    """Writes the synthetic dataset under `out`; returns a small summary."""
    if kitchens < 1 or takes_per_kitchen < 1:
        raise ValueError(f"need at least one kitchen and one take, got {kitchens} and {takes_per_kitchen}")
    if image_size < 8 or image_size % 2:
        raise ValueError(f"--image-size must be even and >= 8 (H.264 yuv420p), got {image_size}")
    if fps <= 0 or traj_rate < fps:
        raise ValueError(f"need fps > 0 and trajectory rate >= fps, got {fps} and {traj_rate}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    activities = sorted(language.ACTIVITIES)
    kits, plans = [], []
    for k in range(kitchens):
        kit = world.make_kitchen(k, np.random.default_rng([seed, k]))
        kits.append(kit)
        order = np.random.default_rng([seed, k, 99]).permutation(len(activities))
        for j in range(takes_per_kitchen):
            activity = activities[int(order[j % len(order)])]
            plans.append((kit, k, j, activity, *build_take(kit, k, j, activity, seed, fps, traj_rate,
                                                           keystep_range)))
    total = sum(len(p[6]) for p in plans)
    specs, truths, sheet_rows = [], {}, []
    bar = tqdm(total=total, desc="rendering synthetic takes", unit="frame", disable=not progress)
    for kit, _, j, activity, plan, spec, T_world_rgb, steps in plans:
        frames, _ = render.render_frames(kit, T_world_rgb, image_size, progress=bar)
        spec.frames = frames
        specs.append(spec)
        truths.setdefault(kit.key, {})[spec.take_name] = _take_truth(plan, spec, activity, steps)
        if j == 0 and len(sheet_rows) < 3:
            # One frame from the middle of each of the first stands, then a walking frame.
            picks = []
            for a, b, name, _ in plan.stands[:5]:
                i = min(int((a + b) / 2 * fps), len(frames) - 1)
                picks.append((name, frames[i]))
            picks.append(("walking", frames[min(int(plan.stands[0][0] * fps) - 3, len(frames) - 1)]))
            sheet_rows.append((kit.key, picks))
    bar.close()

    layout.write_dataset(out, specs, language.rephrasings())
    gt = ground_truth(kits, truths, seed=seed, image_size=image_size, fps=fps, traj_rate=traj_rate)
    _write_json_atomic(out / GROUND_TRUTH, gt)
    if sheet_rows:
        contact_sheet(sheet_rows, out / CONTACT_SHEET)
    return {"kitchens": kitchens, "takes": len(specs), "frames": total,
            "keysteps": sum(len(s.segments) for s in specs)}
