"""Laying out a kitchen at random: units along the walls, an island, the table, a door.

Base units stand against the walls in one of several layouts (`LAYOUTS`: L,
U, galley, one wall plus an island, L plus an island); each unit is a station
(stove, sink, fridge, counter, cabinet, microwave, coffee machine, trash bin)
or a filler, placed along a `UnitRun` (a wall or the island). The table
stands in the open floor with an aisle round it; backsplash bands, a door and
a window go on the walls. `slapjax.sim.world.make_kitchen` draws the room,
calls these in order and retries until every standing spot is reachable.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from slapjax.sim.furniture import FRONTS, Box, Station, plain, rgb, shade

LAYOUTS = ("L", "U", "galley", "island", "L+island")

# Standing spot distance from a station's front face (metres).
STAND_GAP = {"fridge": 0.55, "cabinet": 0.55, "trash": 0.5}
DEFAULT_STAND_GAP = 0.45


@dataclasses.dataclass
class UnitRun:
    """A run of units: world xy = origin + s * along + q * inward (q = distance from the back)."""

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float
    on_wall: bool

    def box(self, s0, s1, q0, q1, z0, z1):
        a = self.origin + s0 * self.along + q0 * self.inward
        b = self.origin + s1 * self.along + q1 * self.inward
        lo = np.array([min(a[0], b[0]), min(a[1], b[1]), z0])
        hi = np.array([max(a[0], b[0]), max(a[1], b[1]), z1])
        return lo, hi

    def point(self, s, q):
        return self.origin + s * self.along + q * self.inward

    @property
    def front(self) -> int:
        return FRONTS.index((int(round(self.inward[0])), int(round(self.inward[1]))))


def _wall_runs(Lx, Ly):
    return {
        "south": UnitRun(
            np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), Lx, True
        ),
        "north": UnitRun(
            np.array([0.0, Ly]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), Lx, True
        ),
        "west": UnitRun(np.array([0.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), Ly, True),
        "east": UnitRun(np.array([Lx, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), Ly, True),
    }


_UNIT_WIDTH = {
    "stove": (0.6, 0.8),
    "sink": (0.9, 1.1),
    "fridge": (0.7, 0.85),
    "cabinet": (0.6, 0.9),
    "counter": (1.0, 1.4),
    "microwave": (0.65, 0.8),
    "coffee_machine": (0.55, 0.7),
    "trash": (0.4, 0.45),
}
_TALL = ("fridge", "cabinet")
BASE_DEPTH, BASE_HEIGHT = 0.6, 0.9


class Builder:
    def __init__(self, rng, looks, H):
        self.rng, self.looks, self.H = rng, looks, H
        self.boxes: list[Box] = []
        self.stations: dict[str, Station] = {}

    def add(self, lo, hi, material, station=None, role="decor") -> int:
        self.boxes.append(Box(np.round(lo, 4), np.round(hi, 4), material, station, role))
        return len(self.boxes) - 1

    def base_material(self, front, top_decal="none", accent=None, top=None):
        lk = self.looks
        return plain(
            lk["cabinet_body"],
            front=front,
            top=top or lk["countertop"],
            front_decal="drawers",
            top_decal=top_decal,
            accent=accent,
        )

    def station_material(self, kind, front, **kw):
        lk = self.looks["stations"][kind]
        return plain(
            lk["colour"],
            front=front,
            pattern=lk["pattern"],
            colour2=lk["colour2"],
            scale=lk["scale"],
            **kw,
        )

    def unit(self, run: UnitRun, kind: str, s0: float, width: float, decor_above: bool):
        """Places one unit of `kind` ([s0, s0 + width] along `run`); returns its station or None."""
        front, H, rng = run.front, self.H, self.rng
        base_depth, worktop = BASE_DEPTH, BASE_HEIGHT
        ids = []
        station_name = kind if kind != "filler" else None
        height = worktop

        def part(box, material, role="body"):
            ids.append(self.add(*box, material, station_name, role))

        if kind == "filler":
            self.add(*run.box(s0, s0 + width, 0, base_depth, 0, worktop), self.base_material(front))
        elif kind == "stove":
            material = self.station_material(
                "stove",
                front,
                top="black",
                accent=(0.82, 0.25, 0.1),
                top_decal="burners",
                front_decal="stove",
            )
            part(run.box(s0, s0 + width, 0, base_depth, 0, worktop), material)
            if run.on_wall and H > 2.3:
                hood = plain("steel", front=front, front_decal="hood", accent="dark grey")
                part(run.box(s0 + 0.02, s0 + width - 0.02, 0, 0.5, 1.78, 2.02), hood, "hood")
                mid = s0 + width / 2
                part(run.box(mid - 0.14, mid + 0.14, 0, 0.25, 2.02, H), hood, "hood")
        elif kind == "sink":
            basin = self.looks["stations"]["sink"]["colour"]
            material = self.base_material(front, top_decal="basin", accent=rgb(basin))
            part(run.box(s0, s0 + width, 0, base_depth, 0, worktop), material)
            tap = plain("silver", front=front)
            tap_s = s0 + width * 0.45
            part(
                run.box(tap_s - 0.02, tap_s + 0.02, 0.04, 0.08, worktop, worktop + 0.32),
                tap,
                "faucet",
            )
            part(
                run.box(tap_s - 0.02, tap_s + 0.02, 0.04, 0.26, worktop + 0.28, worktop + 0.32),
                tap,
                "faucet",
            )
        elif kind == "fridge":
            height = float(rng.uniform(1.8, 2.0))
            material = self.station_material(
                "fridge", front, front_decal="fridge", accent="dark grey"
            )
            part(run.box(s0 + 0.01, s0 + width - 0.01, 0, 0.7, 0, height), material)
        elif kind == "cabinet":
            height = float(min(rng.uniform(2.0, 2.2), H - 0.05))
            material = self.station_material(
                "cabinet", front, front_decal="cupboard", accent="silver"
            )
            part(run.box(s0 + 0.01, s0 + width - 0.01, 0, 0.55, 0, height), material)
        elif kind == "counter":
            board = ("oak", "pine", "walnut", "white")[rng.integers(4)]
            top = self.looks["stations"]["counter"]["colour"]
            material = self.base_material(front, top_decal="board", accent=rgb(board), top=top)
            part(run.box(s0, s0 + width, 0, base_depth, 0, worktop), material)
            # Vegetables and a bowl on the board: small objects that say "food prep".
            veg_s = s0 + width * 0.45
            bowl_s = s0 + width * 0.78
            red, green = plain("red", front=front), plain("green", front=front)
            part(
                run.box(veg_s - 0.04, veg_s + 0.04, 0.3, 0.38, worktop, worktop + 0.07), red, "food"
            )
            part(
                run.box(veg_s + 0.07, veg_s + 0.33, 0.26, 0.31, worktop, worktop + 0.05),
                green,
                "food",
            )
            bowl = plain(self.looks["bowl"], front=front)
            part(
                run.box(bowl_s - 0.1, bowl_s + 0.1, 0.12, 0.32, worktop, worktop + 0.08),
                bowl,
                "food",
            )
        elif kind == "microwave":
            base = self.base_material(front)
            self.add(*run.box(s0, s0 + width, 0, base_depth, 0, worktop), base)
            material = self.station_material(
                "microwave", front, front_decal="microwave", accent="black"
            )
            box = run.box(s0 + 0.08, s0 + width - 0.08, 0.05, 0.45, worktop, worktop + 0.32)
            part(box, material)
            height = worktop + 0.32
        elif kind == "coffee_machine":
            base = self.base_material(front)
            self.add(*run.box(s0, s0 + width, 0, base_depth, 0, worktop), base)
            material = self.station_material(
                "coffee_machine", front, front_decal="coffee", accent="black"
            )
            mid = s0 + width / 2
            part(run.box(mid - 0.16, mid + 0.16, 0.05, 0.4, worktop, worktop + 0.42), material)
            cup = plain("white", front=front)
            part(run.box(mid - 0.04, mid + 0.04, 0.41, 0.49, worktop, worktop + 0.09), cup, "cup")
            height = worktop + 0.42
        elif kind == "trash":
            height = 0.65
            material = self.station_material("trash", front, front_decal="bin", accent="dark grey")
            part(run.box(s0 + 0.03, s0 + width - 0.03, 0.04, 0.4, 0, height), material)
        else:
            raise ValueError(f"unknown unit kind {kind!r}")

        if decor_above and run.on_wall and kind not in _TALL + ("stove", "trash") and H > 2.3:
            top = min(2.2, H - 0.1)
            self.add(
                *run.box(s0 + 0.01, s0 + width - 0.01, 0, 0.35, 1.5, top),
                plain(
                    self.looks["cabinet_body"], front=front, front_decal="cupboard", accent="silver"
                ),
            )
        if station_name is None:
            return None
        depth = {"fridge": 0.7, "cabinet": 0.55, "trash": 0.4}.get(kind, base_depth)
        gap = STAND_GAP.get(kind, DEFAULT_STAND_GAP)
        stand = run.point(s0 + width / 2, depth + gap)
        lo, hi = run.box(s0, s0 + width, 0, depth, 0, 0)
        look = self.looks["stations"][kind]
        station = Station(
            station_name,
            kind,
            look["colour"],
            look["pattern"],
            lo[:2],
            hi[:2],
            height,
            front,
            np.round(stand, 4),
            ids,
        )
        self.stations[station_name] = station
        return station

    def table(self, centre, long_x: bool, side: int):
        look = self.looks["stations"]["table"]
        length, breadth = float(self.rng.uniform(1.1, 1.4)), float(self.rng.uniform(0.7, 0.85))
        sx, sy = (length, breadth) if long_x else (breadth, length)
        cx, cy = centre
        front = (2 if side > 0 else 3) if long_x else (0 if side > 0 else 1)
        top = plain(
            look["colour"],
            front=front,
            pattern=look["pattern"],
            colour2=look["colour2"],
            scale=look["scale"],
            top_decal="plates",
            accent="white",
        )
        ids = [
            self.add(
                np.array([cx - sx / 2, cy - sy / 2, 0.71]),
                np.array([cx + sx / 2, cy + sy / 2, 0.75]),
                top,
                "table",
                "body",
            )
        ]
        leg = plain(look["colour"], front=front)
        for ex in (-1, 1):
            for ey in (-1, 1):
                x, y = cx + ex * (sx / 2 - 0.06), cy + ey * (sy / 2 - 0.06)
                ids.append(
                    self.add(
                        np.array([x - 0.025, y - 0.025, 0.0]),
                        np.array([x + 0.025, y + 0.025, 0.71]),
                        leg,
                        "table",
                        "leg",
                    )
                )
        normal = FRONTS[front]
        half = (sy if long_x else sx) / 2
        stand = np.array([cx, cy]) + np.array(normal) * (half + DEFAULT_STAND_GAP)
        self.stations["table"] = Station(
            "table",
            "table",
            look["colour"],
            look["pattern"],
            np.array([cx - sx / 2, cy - sy / 2]),
            np.array([cx + sx / 2, cy + sy / 2]),
            0.75,
            front,
            np.round(stand, 4),
            ids,
        )


def layout_runs(layout, Lx, Ly, rng):
    """Wall runs [(UnitRun, s_start, s_end)] and an optional island run for a layout."""
    walls = _wall_runs(Lx, Ly)
    corner = BASE_DEPTH + 0.02  # a run starting in a corner leaves the corner to the other run
    island = None
    if layout == "L":
        runs = [(walls["south"], 0.0, Lx - 0.9), (walls["west"], corner, Ly - 0.9)]
    elif layout == "U":
        runs = [
            (walls["south"], 0.0, Lx),
            (walls["west"], corner, Ly - 0.9),
            (walls["east"], corner, Ly - 0.9),
        ]
    elif layout == "galley":
        runs = [(walls["south"], 0.0, Lx - 0.2), (walls["north"], 0.9, Lx)]
    elif layout in ("island", "L+island"):
        runs = [(walls["south"], 0.0, Lx)]
        if layout == "L+island":
            runs.append((walls["west"], corner, Ly - 0.9))
        # The island's back at y_back, its front facing the south run across a 1.2 m aisle.
        x0 = (corner + 1.1) if layout == "L+island" else 1.1
        length = Lx - x0 - 1.1
        y_back = BASE_DEPTH + 1.25 + 0.9
        island = UnitRun(
            np.array([x0, y_back]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), length, False
        )
    else:
        raise ValueError(f"unknown layout {layout!r}")
    return runs, island


def place_units(builder: Builder, runs, island, rng) -> bool:
    kinds = [
        "stove",
        "sink",
        "fridge",
        "cabinet",
        "counter",
        "microwave",
        "coffee_machine",
        "trash",
    ]
    width = {kind: float(np.round(rng.uniform(*_UNIT_WIDTH[kind]), 2)) for kind in kinds}
    assign = {i: [] for i in range(len(runs))}
    on_island = []
    if island is not None:
        pool = [kind for kind in ("counter", "sink", "stove") if width[kind] + 0.3 < island.length]
        rng.shuffle(pool)
        on_island = pool[: int(rng.integers(1, 3))]
        if sum(width[kind] for kind in on_island) + 0.2 > island.length:
            on_island = on_island[:1]
    rest = [kind for kind in kinds if kind not in on_island]
    rng.shuffle(rest)
    rest.sort(key=lambda kind: kind not in _TALL)  # tall units first so each gets a run end
    free = {i: end - start for i, (_, start, end) in enumerate(runs)}
    tall_count = {i: 0 for i in range(len(runs))}
    for kind in rest:
        options = [
            i for i in free if free[i] >= width[kind] and (kind not in _TALL or tall_count[i] < 2)
        ]
        if not options:
            return False
        # Prefer the emptier runs, with some randomness so layouts vary.
        weights = np.array([free[i] for i in options]) ** 2
        i = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        assign[i].append(kind)
        free[i] -= width[kind]
        tall_count[i] += kind in _TALL

    for i, (run, s_start, _) in enumerate(runs):
        units = assign[i]
        tall = [kind for kind in units if kind in _TALL]
        short = [kind for kind in units if kind not in _TALL]
        rng.shuffle(short)
        slack = free[i]
        # Fillers between units while slack allows; the rest is bare wall at the run end.
        seq = []
        for kind in short:
            if slack > 0.5 and rng.random() < 0.4:
                filler_width = float(np.round(rng.uniform(0.3, min(0.7, slack - 0.1)), 2))
                seq.append(("filler", filler_width))
                slack -= filler_width
            seq.append((kind, width[kind]))
        if len(tall) == 2:
            seq = [(tall[0], width[tall[0]])] + seq + [(tall[1], width[tall[1]])]
        elif len(tall) == 1:
            seq = (
                [(tall[0], width[tall[0]])] + seq
                if rng.random() < 0.5
                else seq + [(tall[0], width[tall[0]])]
            )
        # A run that starts in a corner stays there (cabinets meet in the corner).
        s = (
            s_start
            if (s_start > 0 or rng.random() < 0.7)
            else float(np.round(rng.uniform(0, min(slack, 0.5)), 2))
        )
        for kind, unit_width in seq:
            builder.unit(run, kind, s, unit_width, decor_above=rng.random() < 0.75)
            s += unit_width
    if island is not None:
        total = sum(width[kind] for kind in on_island)
        s = float(np.round(rng.uniform(0, max(island.length - total, 0)), 2))
        for kind in on_island:
            builder.unit(island, kind, s, width[kind], decor_above=False)
            s += width[kind]
        if s < island.length - 0.3:
            builder.unit(island, "filler", s, min(island.length - s, 0.8), decor_above=False)
    return True


def add_wall_features(builder: Builder, Lx, Ly, H, rng):
    """Backsplash bands behind runs, a window over the sink (or on a wall) and a door."""
    looks = builder.looks
    tile = plain(
        looks["wall"], pattern="tiles", colour2=shade(rgb(looks["wall"]), 0.75), scale=0.15
    )
    walls = _wall_runs(Lx, Ly)
    used = {name: [] for name in walls}
    for box in builder.boxes:
        if box.lo[2] > 0.1:
            continue
        for name, wall in walls.items():
            q = np.dot((box.lo[:2] + box.hi[:2]) / 2 - wall.origin, wall.inward)
            if q < 0.8:
                span = sorted(
                    (
                        np.dot(box.lo[:2] - wall.origin, wall.along),
                        np.dot(box.hi[:2] - wall.origin, wall.along),
                    )
                )
                used[name].append(span)
    for name, spans in used.items():
        if spans:
            wall = walls[name]
            s0, s1 = min(span[0] for span in spans), max(span[1] for span in spans)
            tile = dataclasses.replace(tile, front=wall.front)
            builder.add(*wall.box(s0, s1, 0, 0.012, BASE_HEIGHT, 1.5), tile)
    # A door in the first gap of at least a metre, a window on a wall without units.
    for name in ("north", "east", "west", "south"):
        wall = walls[name]
        spans = sorted(used[name])
        gaps, covered = [], 0.0
        for s0, s1 in spans:
            if s0 - covered > 1.0:
                gaps.append((covered, s0))
            covered = max(covered, s1)
        if wall.length - covered > 1.0:
            gaps.append((covered, wall.length))
        if gaps:
            g0, g1 = gaps[int(rng.integers(len(gaps)))]
            door_mid = (g0 + g1) / 2
            door = plain(
                "walnut" if rng.random() < 0.5 else "white",
                front=wall.front,
                front_decal="door",
                accent="silver",
            )
            builder.add(
                *wall.box(door_mid - 0.45, door_mid + 0.45, 0, 0.03, 0, 2.05), door, None, "door"
            )
            break
    for name in ("north", "west", "east", "south"):
        wall = walls[name]
        if not used[name] and wall.length > 2.0:
            mid = wall.length * float(rng.uniform(0.35, 0.65))
            window = plain("white", front=wall.front, front_decal="window", accent="light blue")
            builder.add(
                *wall.box(mid - 0.6, mid + 0.6, 0, 0.02, 1.0, min(2.1, H - 0.2)),
                window,
                None,
                "window",
            )
            break


def place_table(builder: Builder, Lx, Ly, rng, walk_ok) -> bool:
    for _ in range(60):
        long_x = bool(rng.random() < 0.5)
        cx, cy = rng.uniform(0.8, Lx - 0.8), rng.uniform(0.8, Ly - 0.8)
        side = 1 if rng.random() < 0.5 else -1
        num_boxes = len(builder.boxes)
        builder.table((cx, cy), long_x, side)
        table = builder.stations["table"]
        # The table needs an aisle round it: 0.75 m to every other floor box.
        ok = True
        for box in builder.boxes[:num_boxes]:
            if box.lo[2] >= 1.2:
                continue
            gap = np.maximum(
                np.maximum(box.lo[:2] - table.footprint_hi, table.footprint_lo - box.hi[:2]), 0
            )
            if np.hypot(*gap) < 0.75:
                ok = False
                break
        margin = np.minimum(table.footprint_lo, np.array([Lx, Ly]) - table.footprint_hi)
        if ok and margin.min() >= 0.7 and walk_ok():
            return True
        del builder.boxes[num_boxes:]
        del builder.stations["table"]
    return False
