"""A vectorised ray caster for the synthetic kitchens (JAX, jitted, CPU is fine).

Cameras are pinhole with a 90 degree field of view and the upright image's
axes (x right, y down, z forward), posed by `T_world_rgb` [4, 4]. Every pixel
casts one ray (or ss x ss rays, averaged) against the kitchen's axis-aligned
boxes with the slab test, and against the inside of the room box (floor,
walls, ceiling). Shading is deliberately simple but reads as depth and
orientation: a per-face diffuse term from a fixed light, darkened box edges
whose width follows distance (about a pixel), soft contact darkening on the
floor next to walls and units, and a mild distance fade. Colours, patterns
and decals (burners, a sink basin, a cutting board, fridge and oven doors,
drawers, a window ...) come from each box's `Material`.

Alongside the colours the renderer returns, per pixel, the index of the
station seen there (into `station_names(kitchen)`, -1 for none); captions are
written from it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from slapjax.sim import furniture, world

FOV_DEG = 90.0
# Material tables are padded to a multiple of this (at least one spare row) so
# kitchens share compiled renderers; each batch of frames only tests the boxes
# in view, padded to a multiple of _CULL_PAD.
_BOX_PAD = 64
_CULL_PAD = 8
_IN_FLIGHT = 3
_LIGHT = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])
_PATTERN = {n: i for i, n in enumerate(furniture.PATTERNS)}
_TOP = {n: i for i, n in enumerate(furniture.TOP_DECALS)}
_FRONT = {n: i for i, n in enumerate(furniture.FRONT_DECALS)}


def station_names(kitchen: world.Kitchen) -> list[str]:
    """The order of station indices in the renderer's station map."""
    return sorted(kitchen.stations)


def focal_length(image_size: int) -> float:
    return (image_size / 2) / np.tan(np.deg2rad(FOV_DEG) / 2)


def intrinsics(image_size: int) -> np.ndarray:
    """K [3, 3] of the pinhole camera frames are rendered with."""
    f = focal_length(image_size)
    return np.array([[f, 0, image_size / 2], [0, f, image_size / 2], [0, 0, 1.0]])


# ---------------------------------------------------------------------------
# Scene packing.
# ---------------------------------------------------------------------------


def pack(kitchen: world.Kitchen) -> dict:
    """Arrays the jitted renderer reads. Materials: boxes, then floor, wall, ceiling."""
    num_boxes = len(kitchen.boxes)
    B = -(-(num_boxes + 1) // _BOX_PAD) * _BOX_PAD
    lo = np.full((B, 3), 1e6, np.float32)  # padding boxes far away, never hit
    hi = np.full((B, 3), 1e6 + 1, np.float32)
    valid = np.zeros(B, bool)
    names = station_names(kitchen)
    sid = np.full(B, -1, np.int32)
    materials = [box.material for box in kitchen.boxes] + [furniture.plain("white")] * (
        B - num_boxes
    )
    materials += [kitchen.floor_material, kitchen.wall_material, kitchen.ceiling_material]
    for i, box in enumerate(kitchen.boxes):
        lo[i], hi[i], valid[i] = box.lo, box.hi, True
        if box.station is not None:
            sid[i] = names.index(box.station)
    on_floor = np.flatnonzero(valid & (lo[:, 2] < 0.05))
    num_floor = -(-(len(on_floor) + 1) // _CULL_PAD) * _CULL_PAD
    floor_idx = np.concatenate([on_floor, np.full(num_floor - len(on_floor), num_boxes)])
    return {
        "lo": lo,
        "hi": hi,
        "valid": valid,
        "sid": sid,
        "n_boxes": num_boxes,
        "floor_lo": jnp.asarray(lo[floor_idx, :2]),
        "floor_hi": jnp.asarray(hi[floor_idx, :2]),
        "rgb": jnp.asarray(np.array([mat.rgb for mat in materials], np.float32)),
        "rgb2": jnp.asarray(np.array([mat.rgb2 for mat in materials], np.float32)),
        "rgb_top": jnp.asarray(np.array([mat.rgb_top for mat in materials], np.float32)),
        "accent": jnp.asarray(np.array([mat.accent for mat in materials], np.float32)),
        "pattern": jnp.asarray(np.array([_PATTERN[mat.pattern] for mat in materials], np.int32)),
        "scale": jnp.asarray(np.array([mat.scale for mat in materials], np.float32)),
        "top_decal": jnp.asarray(np.array([_TOP[mat.top_decal] for mat in materials], np.int32)),
        "front_decal": jnp.asarray(
            np.array([_FRONT[mat.front_decal] for mat in materials], np.int32)
        ),
        "front": jnp.asarray(np.array([mat.front for mat in materials], np.int32)),
        "room": jnp.asarray(np.asarray(kitchen.size, np.float32)),
    }


# ---------------------------------------------------------------------------
# Shading helpers (all elementwise over pixels).
# ---------------------------------------------------------------------------


def _fract(x):
    return x - jnp.floor(x)


def _pattern(kind, u, v, s):
    """1 where the second colour shows."""
    fu, fv = _fract(u / s), _fract(v / s)
    cu, cv = jnp.floor(u / s), jnp.floor(v / s)
    options = [
        jnp.zeros_like(u),  # solid
        (fv < 0.5).astype(u.dtype),  # hstripes
        (fu < 0.5).astype(u.dtype),  # vstripes
        (jnp.mod(cu + cv, 2) > 0.5).astype(u.dtype),  # checker
        ((fu - 0.5) ** 2 + (fv - 0.5) ** 2 < 0.09).astype(u.dtype),  # dots
        ((fu < 0.06) | (fv < 0.06)).astype(u.dtype),  # tiles (grout lines)
        # planks: seams across, staggered joints, and a per-plank tone
        jnp.clip(
            (fu < 0.05) + (_fract(v / (4 * s) + 0.37 * cu) < 0.015) + 0.35 * _fract(cu * 0.618),
            0,
            1,
        ),
        (_fract((u + v) / s) < 0.5).astype(u.dtype),  # diagonal
    ]
    return jnp.select([kind == i for i in range(len(options))], options, 0.0)


def _rect(a, b, a0, a1, b0, b1):
    return (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)


def _frame(a, b, a0, a1, b0, b1, wa, wb):
    """Outline of a rectangle with line widths wa (in a) and wb (in b)."""
    inner = _rect(a, b, a0 + wa, a1 - wa, b0 + wb, b1 - wb)
    return _rect(a, b, a0, a1, b0, b1) & ~inner


def _mix(col, mask, c):
    return jnp.where(mask[..., None], jnp.broadcast_to(c, col.shape), col)


def _top_decals(col, kind, a, c, W, D, accent):
    dark, black, white = (
        jnp.array([0.22, 0.22, 0.24]),
        jnp.array([0.06, 0.06, 0.07]),
        jnp.array([0.95, 0.95, 0.95]),
    )
    # burners: four rings
    burn = kind == _TOP["burners"]
    ring = jnp.full_like(a, 9.0)
    for ac, cc in ((0.28, 0.3), (0.72, 0.3), (0.28, 0.7), (0.72, 0.7)):
        ring = jnp.minimum(ring, jnp.hypot((a - ac) * W, (c - cc) * D))
    col = _mix(col, burn & (ring < 0.095), dark)
    col = _mix(col, burn & (ring < 0.075), black)
    col = _mix(col, burn & (ring > 0.035) & (ring < 0.05), accent)
    # basin: a darker rectangle with a rim and a drain
    basin = kind == _TOP["basin"]
    inside = _rect(a, c, 0.16, 0.74, 0.18, 0.82)
    col = _mix(col, basin & inside, accent)
    col = _mix(col, basin & _rect(a, c, 0.19, 0.71, 0.22, 0.78), accent * 0.6)
    col = _mix(col, basin & (jnp.hypot((a - 0.45) * W, (c - 0.5) * D) < 0.025), black)
    # cutting board
    board = kind == _TOP["board"]
    col = _mix(col, board & _rect(a, c, 0.18, 0.75, 0.25, 0.88), accent)
    col = _mix(
        col, board & _frame(a, c, 0.18, 0.75, 0.25, 0.88, 0.012 / W, 0.012 / D), accent * 0.7
    )
    # plates on the table
    plates = kind == _TOP["plates"]
    plate = jnp.minimum(
        jnp.hypot((a - 0.28) * W, (c - 0.5) * D), jnp.hypot((a - 0.72) * W, (c - 0.5) * D)
    )
    col = _mix(col, plates & (plate < 0.12), white * 0.85)
    col = _mix(col, plates & (plate < 0.085), white)
    return col


def _front_decals(col, kind, a, b, W, Hz, accent):
    dark, black = jnp.array([0.2, 0.2, 0.22]), jnp.array([0.07, 0.07, 0.09])
    silver, glass = jnp.array([0.8, 0.8, 0.82]), jnp.array([0.1, 0.11, 0.14])
    lw, lh = 0.008 / W, 0.008 / Hz  # line widths in face units
    # stove: knobs, an oven window and a handle
    stove = kind == _FRONT["stove"]
    knobs = (b > 0.86) & (b < 0.94)
    knob_cols = jnp.zeros_like(a, bool)
    for ai in (0.15, 0.32, 0.5, 0.68, 0.85):
        knob_cols = knob_cols | (jnp.abs(a - ai) * W < 0.022)
    col = _mix(col, stove & knobs & knob_cols, black)
    col = _mix(col, stove & _rect(a, b, 0.12, 0.88, 0.18, 0.64), dark)
    col = _mix(col, stove & _rect(a, b, 0.17, 0.83, 0.24, 0.58), glass)
    col = _mix(col, stove & _rect(a, b, 0.15, 0.85, 0.7, 0.74), silver)
    # fridge: door split and two handles
    fridge = kind == _FRONT["fridge"]
    col = _mix(col, fridge & (jnp.abs(b - 0.62) < lh), dark)
    handle = (jnp.abs(a - 0.88) * W < 0.016) & (
        ((b > 0.66) & (b < 0.82)) | ((b > 0.36) & (b < 0.56))
    )
    col = _mix(col, fridge & handle, accent)
    # microwave: window and control panel
    microwave = kind == _FRONT["microwave"]
    col = _mix(col, microwave & _rect(a, b, 0.06, 0.66, 0.12, 0.88), glass)
    col = _mix(col, microwave & _rect(a, b, 0.74, 0.92, 0.62, 0.84), jnp.array([0.35, 0.75, 0.5]))
    col = _mix(col, microwave & _rect(a, b, 0.74, 0.92, 0.15, 0.5) & (_fract(b * 6) < 0.4), dark)
    # cupboard doors: two panels, split line, knobs
    cupboard = kind == _FRONT["cupboard"]
    panels = _frame(a, b, 0.07, 0.43, 0.05, 0.95, 2 * lw, 2 * lh) | _frame(
        a, b, 0.57, 0.93, 0.05, 0.95, 2 * lw, 2 * lh
    )
    col = _mix(col, cupboard & (panels | (jnp.abs(a - 0.5) < lw)), col * 0.7)
    knob = jnp.minimum(
        jnp.hypot((a - 0.46) * W, (b - 0.5) * Hz), jnp.hypot((a - 0.54) * W, (b - 0.5) * Hz)
    )
    col = _mix(col, cupboard & (knob < 0.016), accent)
    # drawers: a drawer above two doors, handles, a dark toe kick
    drawers = kind == _FRONT["drawers"]
    col = _mix(
        col,
        drawers & ((jnp.abs(b - 0.78) < lh) | ((jnp.abs(a - 0.5) < lw) & (b < 0.78))),
        col * 0.6,
    )
    handles = _rect(a, b, 0.4, 0.6, 0.85, 0.88) | (
        _rect(a, b, 0.0, 1.0, 0.58, 0.7)
        & ((jnp.abs(a - 0.44) * W < 0.01) | (jnp.abs(a - 0.56) * W < 0.01))
    )
    col = _mix(col, drawers & handles, silver)
    col = _mix(col, drawers & (b * Hz < 0.08), col * 0.45)
    # coffee machine: dark recess, a lit display
    coffee = kind == _FRONT["coffee"]
    col = _mix(col, coffee & _rect(a, b, 0.22, 0.78, 0.06, 0.55), black)
    col = _mix(col, coffee & _rect(a, b, 0.3, 0.7, 0.72, 0.88), jnp.array([0.55, 0.85, 0.95]))
    # bin: lid band and pedal
    rubbish_bin = kind == _FRONT["bin"]
    col = _mix(col, rubbish_bin & (b > 0.88), col * 0.55)
    col = _mix(col, rubbish_bin & (b < 0.08) & (jnp.abs(a - 0.5) < 0.18), black)
    # window: sky glass with a white frame and cross bars
    window = kind == _FRONT["window"]
    glass_in = (
        _rect(a, b, 0.05, 0.95, 0.06, 0.94) & (jnp.abs(a - 0.5) > 0.02) & (jnp.abs(b - 0.5) > 0.02)
    )
    sky = accent * (0.75 + 0.35 * b[..., None])
    col = jnp.where((window & glass_in)[..., None], sky, col)
    # door: two panels and a handle
    door = kind == _FRONT["door"]
    door_panels = _frame(a, b, 0.12, 0.88, 0.08, 0.45, 2 * lw, 2 * lh) | _frame(
        a, b, 0.12, 0.88, 0.55, 0.92, 2 * lw, 2 * lh
    )
    col = _mix(col, door & door_panels, col * 0.7)
    col = _mix(col, door & (jnp.hypot((a - 0.88) * W, (b - 0.48) * Hz) < 0.025), accent)
    # hood: vent slits
    hood = kind == _FRONT["hood"]
    col = _mix(col, hood & _rect(a, b, 0.2, 0.8, 0.2, 0.7) & (_fract(b * Hz / 0.04) < 0.45), accent)
    return col


# ---------------------------------------------------------------------------
# The ray caster.
# ---------------------------------------------------------------------------


def _shade(scene, boxes, o, d):
    """Colours [R, 3] and station ids [R] for rays o [3], d [R, 3].

    `boxes` holds the boxes to test (lo, hi, valid, sid, index into the
    material table); the material table has B box rows, then floor, wall, ceiling.
    """
    lo, hi, valid = boxes["lo"], boxes["hi"], boxes["valid"]
    B = scene["rgb"].shape[0] - 3
    d = jnp.where(jnp.abs(d) < 1e-8, 1e-8, d)
    inv = 1.0 / d
    # Slab test against every box: t of entry per axis [R, B, 3].
    t1 = (lo[None] - o) * inv[:, None]
    t2 = (hi[None] - o) * inv[:, None]
    tmin_ax = jnp.minimum(t1, t2)
    tnear = tmin_ax.max(-1)
    tfar = jnp.maximum(t1, t2).min(-1)
    hit = valid[None] & (tfar >= tnear) & (tnear > 1e-3)
    tbox = jnp.where(hit, tnear, jnp.inf)
    best = jnp.argmin(tbox, axis=1)
    tb = jnp.take_along_axis(tbox, best[:, None], 1)[:, 0]
    axis_box = jnp.argmax(jnp.take_along_axis(tmin_ax, best[:, None, None], 1)[:, 0], -1)
    # The inside of the room: where the ray leaves it.
    room = scene["room"]
    texit = jnp.where(d > 0, (room - o) * inv, -o * inv)
    troom = texit.min(-1)
    axis_room = jnp.argmin(texit, -1)

    on_box = tb < troom
    t = jnp.where(on_box, tb, troom)
    axis = jnp.where(on_box, axis_box, axis_room)
    ray_sign = jnp.take_along_axis(jnp.sign(d), axis[:, None], 1)[:, 0]
    normal_sign = -ray_sign  # faces look back along the ray
    p = o + t[:, None] * d
    floor = (~on_box) & (axis == 2) & (normal_sign > 0)
    ceiling = (~on_box) & (axis == 2) & (normal_sign < 0)
    mat = jnp.where(
        on_box, boxes["index"][best], jnp.where(floor, B, jnp.where(ceiling, B + 2, B + 1))
    )
    blo = jnp.where(on_box[:, None], lo[best], 0.0)
    bhi = jnp.where(on_box[:, None], hi[best], room)
    size = bhi - blo
    q = p - blo

    # In-plane face coordinates (metres) for patterns and edges.
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    u = jnp.where(axis == 0, qy, qx)
    v = jnp.where(axis == 2, qy, qz)
    su = jnp.where(axis == 0, size[:, 1], size[:, 0])
    sv = jnp.where(axis == 2, size[:, 1], size[:, 2])

    material_of = lambda name: scene[name][mat]
    base = (
        material_of("rgb")
        + (material_of("rgb2") - material_of("rgb"))
        * _pattern(material_of("pattern"), u, v, material_of("scale"))[:, None]
    )
    is_top = on_box & (axis == 2) & (normal_sign > 0)
    top_decal = material_of("top_decal")
    top_col = jnp.where((top_decal == _TOP["plates"])[:, None], base, material_of("rgb_top"))
    col = jnp.where(is_top[:, None], top_col, base)

    # Front-relative coordinates: a across (viewer's left to right), b up, c depth from the
    # front edge.
    front = material_of("front")
    f_axis = jnp.where(front < 2, 0, 1)
    f_pos = (front == 0) | (front == 2)
    sx, sy, sz = size[:, 0], size[:, 1], size[:, 2]
    a = jnp.select(
        [front == 0, front == 1, front == 2], [qy / sy, 1 - qy / sy, 1 - qx / sx], qx / sx
    )
    c = jnp.select(
        [front == 0, front == 1, front == 2], [1 - qx / sx, qx / sx, 1 - qy / sy], qy / sy
    )
    W = jnp.where(f_axis == 0, sy, sx)
    D = jnp.where(f_axis == 0, sx, sy)
    b = qz / sz
    is_front = on_box & (axis == f_axis) & ((normal_sign > 0) == f_pos)
    accent = material_of("accent")
    col = jnp.where(is_top[:, None], _top_decals(col, top_decal, a, c, W, D, accent), col)
    col = jnp.where(
        is_front[:, None], _front_decals(col, material_of("front_decal"), a, b, W, sz, accent), col
    )

    # Lighting: diffuse from a fixed direction, brighter floor, dim ceiling.
    n = jax.nn.one_hot(axis, 3) * normal_sign[:, None]
    lam = jnp.clip(n @ jnp.asarray(_LIGHT, jnp.float32), 0.0, 1.0)
    light = 0.6 + 0.4 * lam
    light = jnp.where(ceiling, 0.85, light)
    # Edges about a pixel wide at any distance, so boxes read as solids.
    edge = jnp.minimum(jnp.minimum(u, su - u), jnp.minimum(v, sv - v))
    light = light * jnp.where(edge < 0.012 * t, 0.62, 1.0)
    # Contact darkening on the floor near walls and floor-standing boxes.
    flo, fhi = scene["floor_lo"], scene["floor_hi"]
    gap = jnp.maximum(jnp.maximum(flo[None] - p[:, None, :2], p[:, None, :2] - fhi[None]), 0.0)
    dbox = jnp.hypot(gap[..., 0], gap[..., 1]).min(-1)
    dwall = jnp.minimum(
        jnp.minimum(p[:, 0], room[0] - p[:, 0]), jnp.minimum(p[:, 1], room[1] - p[:, 1])
    )
    ao = 1.0 - 0.4 * jnp.exp(-jnp.minimum(dbox, dwall) / 0.12)
    light = light * jnp.where(floor, ao, 1.0)
    light = light * (0.8 + 0.2 * jnp.exp(-t / 5.0))
    rgb = jnp.clip(col * light[:, None], 0.0, 1.0)
    sid = jnp.where(on_box, boxes["sid"][best], -1)
    return rgb, sid


@functools.partial(jax.jit, static_argnames=("size", "ss"))
def _render_batch(scene, boxes, T_world_rgb, size: int, ss: int):
    """rgb float [N, size, size, 3], station ids [N, size, size] for poses [N, 4, 4]."""
    n = size * ss
    f = (n / 2) / np.tan(np.deg2rad(FOV_DEG) / 2)
    pix = (jnp.arange(n, dtype=jnp.float32) + 0.5 - n / 2) / f
    yy, xx = jnp.meshgrid(pix, pix, indexing="ij")
    dirs_cam = jnp.stack([xx, yy, jnp.ones_like(xx)], -1).reshape(-1, 3)

    def one(T):
        R, o = T[:3, :3], T[:3, 3]
        rgb, sid = _shade(scene, boxes, o, dirs_cam @ R.T)
        rgb = rgb.reshape(size, ss, size, ss, 3).mean((1, 3))
        # The station id of each output pixel: its centre sample's.
        sid = sid.reshape(size, ss, size, ss)[:, ss // 2, :, ss // 2]
        return rgb, sid

    return jax.lax.map(one, T_world_rgb.astype(jnp.float32))


def _visible_boxes(scene, T_world_rgb) -> np.ndarray:
    """Indices of boxes that may be in view of any of the poses (a conservative frustum test)."""
    n = scene["n_boxes"]
    lo, hi = scene["lo"][:n], scene["hi"][:n]
    corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)
    pts = lo[:, None] + corners[None] * (hi - lo)[:, None]  # [n, 8, 3]
    R, o = T_world_rgb[:, :3, :3], T_world_rgb[:, :3, 3]
    cam = np.einsum("fji,fnkj->fnki", R, pts[None] - o[:, None, None])  # [F, n, 8, 3]
    x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
    slack = 0.02  # metres: keeps boxes grazing a frustum plane
    outside = (
        (z < 0.01).all(-1)
        | (x > z + slack).all(-1)
        | (-x > z + slack).all(-1)
        | (y > z + slack).all(-1)
        | (-y > z + slack).all(-1)
    )
    return np.flatnonzero(~outside.all(0))


def _box_subset(scene, idx, size: int | None = None):
    size = size or max(_CULL_PAD, -(-len(idx) // _CULL_PAD) * _CULL_PAD)
    # Padding rows point at the first padding box of the table: invalid, never hit.
    full = np.concatenate([idx, np.full(size - len(idx), scene["n_boxes"])]).astype(np.int32)
    return {
        "lo": jnp.asarray(scene["lo"][full]),
        "hi": jnp.asarray(scene["hi"][full]),
        "valid": jnp.asarray(scene["valid"][full]),
        "sid": jnp.asarray(scene["sid"][full]),
        "index": jnp.asarray(full),
    }


_SCENES: dict[int, tuple] = {}


def _scene(kitchen):
    # Packed scenes are cached per kitchen object (keyed by id, kept alive by the tuple).
    hit = _SCENES.get(id(kitchen))
    if hit is None or hit[0] is not kitchen:
        if len(_SCENES) > 64:
            _SCENES.clear()
        hit = _SCENES[id(kitchen)] = (kitchen, pack(kitchen))
    return hit[1]


def render_frames(
    kitchen: world.Kitchen,
    T_world_rgb,
    image_size: int,
    *,
    ss: int = 1,
    batch: int = 32,
    progress=None,
    cull: bool = True,
):
    """Renders poses [N, 4, 4]: (rgb uint8 [N, H, W, 3], station ids int16 [N, H, W]).

    `progress` (e.g. a tqdm bar) gets `.update(count)` after each batch. `cull`: test each
    batch's rays only against the boxes in its view (fast for many frames of one kitchen,
    but every new number of boxes in view compiles again); False tests every box, in
    shapes that depend only on the packed table's size, so a few views of each of many
    kitchens compile once.
    """
    poses = np.asarray(T_world_rgb, np.float32)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"render_frames wants poses [N, 4, 4], got {poses.shape}")
    scene = _scene(kitchen)
    tables = {
        name: v for name, v in scene.items() if name not in ("lo", "hi", "valid", "sid", "n_boxes")
    }
    every = None
    if not cull:
        # The floor-contact boxes padded to the table's size too, with far-away boxes as pack does.
        size = len(scene["lo"])
        far = np.full((size - tables["floor_lo"].shape[0], 2), 1e6, np.float32)
        tables["floor_lo"] = jnp.concatenate([tables["floor_lo"], far])
        tables["floor_hi"] = jnp.concatenate([tables["floor_hi"], far + 1])
        every = _box_subset(scene, np.arange(scene["n_boxes"]), size)
    rgbs, sids, pending = [], [], []

    def collect():
        rgb, sid, count = pending.pop(0)
        rgbs.append(np.asarray(rgb)[:count])
        sids.append(np.asarray(sid)[:count])
        if progress is not None:
            progress.update(count)

    for i in range(0, len(poses), batch):
        chunk = poses[i : i + batch]
        count = len(chunk)
        # A fixed batch shape: one compilation per (number of boxes in view, image size).
        chunk = (
            np.concatenate([chunk, np.repeat(chunk[-1:], batch - count, 0)])
            if count < batch
            else chunk
        )
        boxes = every or _box_subset(scene, _visible_boxes(scene, chunk.astype(np.float64)))
        pending.append(
            (*_render_batch(tables, boxes, jnp.asarray(chunk), int(image_size), int(ss)), count)
        )
        # Dispatch is asynchronous: keep a few batches in flight so the cores stay busy.
        if len(pending) > _IN_FLIGHT:
            collect()
    while pending:
        collect()
    rgb = np.concatenate(rgbs) if rgbs else np.zeros((0, image_size, image_size, 3), np.float32)
    sid = np.concatenate(sids) if sids else np.zeros((0, image_size, image_size), np.int32)
    return (np.clip(rgb * 255 + 0.5, 0, 255)).astype(np.uint8), sid.astype(np.int16)


def render_view(kitchen: world.Kitchen, T_world_rgb, image_size: int) -> np.ndarray:
    """One upright RGB view (uint8 [H, W, 3]) from camera pose T_world_rgb [4, 4].

    The camera has the upright image's axes (x right, y down, z forward) and a
    90 degree field of view; a robot's camera in navigation renders through this.
    """
    pose = np.asarray(T_world_rgb, np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"render_view wants one pose [4, 4], got {pose.shape}")
    rgb, _ = render_frames(kitchen, pose[None], image_size, batch=1)
    return rgb[0]
