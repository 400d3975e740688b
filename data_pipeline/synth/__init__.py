"""The synthetic kitchens: a seeded world, written in the Ego-Exo4D layout.

    python -m data_pipeline synth --out ROOT [--kitchens 12] [--takes-per-kitchen 3] [--seed 0]
        [--image-size 96] [--fps 10] [--trajectory-rate 100] [--keysteps 6 12]

Modules: `world` (rooms, stations, looks, free space), `render` (the ray
caster), `language` (keysteps, rephrasings, activities, captions), `motion`
(the person's head motion and keystep segments), `dataset` (generation and
the files below), `cli` (the command).

Files under ROOT besides the Ego-Exo4D layout (takes.json, captures/,
annotations/keystep_{train,val}.json, takes/<take>/{trajectory,
frame_aligned_videos}/):
  * `rephrasings.json`: {keystep description: [rephrasings]}. The description
    is the keystep's `step_name` (what the reader uses as the task text); each
    segment's `step_description` is one of its rephrasings, as an annotator's
    free text would be. Pass it to `prepare --rephrasings`.
  * `contact_sheet.png`: frames from the first take of three kitchens.
  * `synth_ground_truth.json`, schema (version 1; metres, world frame +z up,
    the same frame as the trajectories):

    schema_version, seed, image_size, fps, trajectory_rate_hz
    camera: {model: "pinhole", fov_deg: 90, K: 3x3 for image_size,
             T_device_rgb: 4x4 (upright RGB axes x right, y down, z forward)}
    keysteps: {str(step_unique_id): {name (short label), description (= step_name), kind}}
    kitchens: {"<university_name>/<physical_setting_uid>" (e.g. "synth/1001"): {
      index: int, layout: "L" | "U" | "galley" | "island" | "L+island"
      room: {size: [Lx, Ly, H]}        the room is [0, Lx] x [0, Ly] x [0, H]
      walls: [{name, start: [x, y], end: [x, y], height, colour}]  (4, counter-clockwise)
      look: {wall: colour name, floor: [pattern, colour, colour2]}
      start: [x, y]                    where takes begin
      boxes: [{lo: [x, y, z], hi: [x, y, z], station: name | null,
               role: "body" | "hood" | "faucet" | "food" | "cup" | "leg" | "door" | "window" | "decor",
               material: {rgb, rgb2, rgb_top, accent: [r, g, b] in 0..1, pattern, scale,
                          top_decal, front_decal, front: index into world.FRONTS}}]
      stations: {name: {kind, colour (name), rgb, pattern,
                        footprint: {lo: [x, y], hi: [x, y]}, height (top, m),
                        front: [nx, ny] (outward normal of the working side),
                        stand: [x, y, z]  the standing spot; z is the mean head
                                          height of this kitchen's takes,
                        boxes: [indices into boxes]}}
                 (one station per kind; names are the kinds: stove, sink, fridge, counter,
                  cabinet, table, microwave, coffee_machine, trash)
      occupancy: {resolution: 0.05, origin: [0, 0], shape: [ny, nx], free: ".", occupied: "#",
                  rows: [ny strings of nx chars]}  row j, char i is the cell centred at
                  origin + ((i + .5) r, (j + .5) r); occupied = inside the footprint of a
                  box reaching below 1.2 m (wall cabinets and hoods don't block)
      takes: {take_name: {take_uid, activity, scenario, head_height, duration_s,
                          keysteps: {str(step_unique_id): station name},
                          segments: [{start, end (s from the first frame), step_unique_id, station}],
                          stands: [{start, end, station, spot: [x, y]}]}}}}

Python API for the navigation and evaluation code:
  * `load_kitchens(root) -> {kitchen key: world.Kitchen}` from the ground-truth file;
  * `render_view(kitchen, T_world_rgb, image_size) -> uint8 [H, W, 3]`;
  * `Kitchen.occupancy()`, `Kitchen.walkable()`, `Kitchen.stations[name].stand`.
"""

from __future__ import annotations

import json
from pathlib import Path

from data_pipeline.synth.render import render_frames, render_view
from data_pipeline.synth.world import Kitchen

GROUND_TRUTH = "synth_ground_truth.json"


def load_ground_truth(root) -> dict:
    path = Path(root) / GROUND_TRUTH
    if not path.exists():
        raise FileNotFoundError(f"{path}: no synthetic ground truth (write it with `python -m data_pipeline synth`)")
    try:
        gt = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if gt.get("schema_version") != 1:
        raise ValueError(f"{path}: schema_version {gt.get('schema_version')!r}, expected 1")
    return gt


def load_kitchens(root) -> dict[str, Kitchen]:
    """Rebuilds every kitchen of ROOT/synth_ground_truth.json, keyed "<university>/<setting uid>"."""
    gt = load_ground_truth(root)
    return {key: Kitchen.from_json(key, d) for key, d in gt["kitchens"].items()}


__all__ = ["GROUND_TRUTH", "Kitchen", "load_ground_truth", "load_kitchens", "render_frames", "render_view"]
