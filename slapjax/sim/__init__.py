"""The synthetic kitchens' world, simulated: rooms, a person, a renderer, words.

Modules: `world` (the kitchen: rooms, stations, free space), `furniture`
(looks, materials, boxes and stations), `layout` (how units are placed along
walls and islands), `motion` (the
person's head motion and keystep segments), `render` (the jitted box ray
caster), `language` (keysteps, rephrasings, activities, captions), `views`
(captioned novel views for CLIP pretraining), `robot_views` (poses anywhere
on the free floor, rendered: the evaluation's novel-view cells), `ground_truth` (the one loader
of the ground-truth file) and `draw` (the kitchen seen from above, for plots).
Navigation and CLIP pretraining use it directly; `data_pipeline.synth` turns
simulated takes into the Ego-Exo4D layout.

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
    keysteps: {str(step_unique_id): {name (short label), description (= step_name), kind,
                                     stations: [kind] or [kind, second kind]}}
               `stations`: the station kinds the keystep may be done at (its first is `kind`);
               a take does a two-station keystep at both (two segments, other steps between
               them) or at one of them. Files written before `stations` existed lack it:
               read it as [kind] (`GroundTruth.keystep_stations`).
    kitchens: {"<university_name>/<physical_setting_uid>" (e.g. "synth/1001"): {
      index: int, layout: "L" | "U" | "galley" | "island" | "L+island"
      room: {size: [Lx, Ly, H]}        the room is [0, Lx] x [0, Ly] x [0, H]
      walls: [{name, start: [x, y], end: [x, y], height, colour}]  (4, counter-clockwise)
      look: {wall: colour name, floor: [pattern, colour, colour2]}
      start: [x, y]                    where takes begin
      boxes: [{lo: [x, y, z], hi: [x, y, z], station: name | null,
               role: "body" | "hood" | "faucet" | "food" | "cup" | "leg" | "door"
                     | "window" | "decor",
               material: {rgb, rgb2, rgb_top, accent: [r, g, b] in 0..1, pattern, scale,
                          top_decal, front_decal, front: index into furniture.FRONTS}}]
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
                          keysteps: {str(step_unique_id): station name (of its first visit)},
                          modes: {str(step_unique_id): [station names, distinct, in order of
                                  first visit]}  one entry for a one-place task, two when a
                                  two-station keystep was done at both; every segment's
                                  station is one of them (older files lack `modes`: read
                                  `GroundTruth.take_modes`, which derives it from segments)
                          segments: [{start, end (s from the first frame),
                                      step_unique_id, station}],
                          stands: [{start, end, station, spot: [x, y]}]}}}}

Python API:
  * `ground_truth.load(root) -> GroundTruth` (kitchens as `world.Kitchen`,
    head heights, keysteps; `keystep_stations(id)`, `take_modes(kitchen, take)` and
    `mode_spots(kitchen, take)` for the tasks done in more than one place);
  * `render.render_view(kitchen, T_world_rgb, image_size) -> uint8 [H, W, 3]`;
  * `Kitchen.occupancy()`, `Kitchen.walkable()`, `Kitchen.stations[name].stand`.
"""
