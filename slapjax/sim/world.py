"""Kitchens: rooms of axis-aligned boxes with stations, looks and free space.

A kitchen is a rectangular room [0, Lx] x [0, Ly] x [0, H] (metres, +z up)
holding boxes. Each box carries a `Material` (side colour and pattern, top
colour, decals such as burners or a fridge door, and which way its front
faces) and, when it belongs to a station, that station's name. Stations are
the places keysteps happen (one per kind: stove, sink, fridge, counter,
cabinet, table, microwave, coffee machine, trash bin); each has a standing
spot on the floor in front of it. Base units stand against the walls in one of
several layouts (L, U, galley, one wall plus an island, L plus an island), the
table stands in the open floor; per kitchen, colours and patterns are drawn so
that kitchens are told apart by sight.

`Kitchen.to_json` / `Kitchen.from_json` round-trip everything the renderer and
the ground-truth file need.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

# ---------------------------------------------------------------------------
# Looks.
# ---------------------------------------------------------------------------

PATTERNS = ("solid", "hstripes", "vstripes", "checker", "dots", "tiles", "planks", "diagonal")
TOP_DECALS = ("none", "burners", "basin", "board", "plates")
FRONT_DECALS = ("none", "stove", "fridge", "microwave", "cupboard", "drawers", "coffee", "bin", "window", "door",
                "hood")
# Front directions: the outward normal of a box's front face.
FRONTS = ((1, 0), (-1, 0), (0, 1), (0, -1))

COLOURS = {
    "white": (0.92, 0.92, 0.9), "cream": (0.93, 0.88, 0.74), "black": (0.12, 0.12, 0.13),
    "steel": (0.66, 0.68, 0.7), "silver": (0.78, 0.79, 0.8), "grey": (0.5, 0.5, 0.52),
    "dark grey": (0.3, 0.3, 0.32), "red": (0.78, 0.14, 0.12), "maroon": (0.45, 0.1, 0.13),
    "orange": (0.92, 0.5, 0.15), "yellow": (0.95, 0.8, 0.2), "green": (0.2, 0.58, 0.28),
    "olive": (0.45, 0.47, 0.2), "sage": (0.62, 0.7, 0.55), "mint": (0.7, 0.9, 0.78),
    "teal": (0.1, 0.5, 0.52), "light blue": (0.6, 0.78, 0.92), "blue": (0.18, 0.35, 0.75),
    "navy": (0.12, 0.17, 0.38), "lavender": (0.75, 0.7, 0.88), "purple": (0.45, 0.25, 0.6),
    "pink": (0.94, 0.7, 0.75), "peach": (0.96, 0.78, 0.62), "beige": (0.85, 0.78, 0.64),
    "oak": (0.72, 0.55, 0.33), "walnut": (0.42, 0.28, 0.17), "pine": (0.85, 0.7, 0.45),
    "terracotta": (0.72, 0.38, 0.25), "brown": (0.45, 0.3, 0.2),
}

WALL_COLOURS = ("cream", "mint", "light blue", "pink", "yellow", "grey", "lavender", "peach", "white", "sage",
                "beige", "teal")
FLOOR_LOOKS = (("checker", "black", "white"), ("tiles", "beige", "grey"), ("planks", "oak", "walnut"),
               ("checker", "terracotta", "cream"), ("solid", "dark grey", "grey"), ("tiles", "white", "dark grey"),
               ("planks", "pine", "brown"), ("diagonal", "blue", "white"), ("checker", "green", "cream"),
               ("tiles", "terracotta", "beige"), ("planks", "walnut", "black"), ("dots", "grey", "white"))
FLOOR_WORDS = {"checker": "checkered", "tiles": "tiled", "planks": "wooden", "solid": "plain", "diagonal": "striped",
               "dots": "speckled"}
CABINET_BODY = ("white", "navy", "sage", "oak", "walnut", "grey", "black", "red", "teal", "yellow", "cream", "olive")
COUNTERTOPS = ("white", "black", "oak", "grey", "beige", "dark grey")
KIND_COLOURS = {
    "stove": ("black", "steel", "white", "red", "cream", "dark grey"),
    "sink": ("steel", "white", "black", "silver"),
    "fridge": ("white", "steel", "red", "light blue", "black", "cream", "green", "orange"),
    "cabinet": ("oak", "walnut", "navy", "teal", "white", "olive", "maroon", "purple"),
    "counter": ("white", "grey", "beige", "navy", "sage", "yellow"),
    "microwave": ("black", "white", "steel", "red", "blue"),
    "coffee_machine": ("red", "black", "silver", "teal", "orange", "yellow"),
    "trash": ("grey", "green", "blue", "yellow", "black", "red"),
    "table": ("oak", "walnut", "white", "black", "pine", "red"),
}
STATION_PATTERNS = ("solid", "hstripes", "vstripes", "checker", "dots", "diagonal")

LAYOUTS = ("L", "U", "galley", "island", "L+island")

# Person and room clearances (metres).
PERSON_RADIUS = 0.25
STAND_GAP = {"fridge": 0.55, "cabinet": 0.55, "trash": 0.5}  # front face -> standing spot
DEFAULT_STAND_GAP = 0.45
GRID_RESOLUTION = 0.05


def rgb(name: str) -> tuple[float, float, float]:
    return COLOURS[name]


def _shade(c, f):
    return tuple(float(np.clip(v * f, 0, 1)) for v in c)


@dataclasses.dataclass
class Material:
    rgb: tuple  # side colour
    rgb2: tuple  # pattern colour
    rgb_top: tuple  # top-face colour
    accent: tuple  # decal colour (burner rings, handles, the cutting board ...)
    pattern: str = "solid"
    scale: float = 0.2  # pattern period, metres
    top_decal: str = "none"
    front_decal: str = "none"
    front: int = 2  # index into FRONTS

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("rgb", "rgb2", "rgb_top", "accent"):
            d[k] = [round(float(v), 4) for v in d[k]]
        d["scale"] = round(float(self.scale), 4)
        return d

    @classmethod
    def from_json(cls, d: dict) -> Material:
        return cls(**{**d, **{k: tuple(d[k]) for k in ("rgb", "rgb2", "rgb_top", "accent")}})


def plain(colour, front=2, pattern="solid", colour2=None, scale=0.2, top=None, accent=None, top_decal="none",
          front_decal="none") -> Material:
    c = rgb(colour) if isinstance(colour, str) else colour
    c2 = rgb(colour2) if isinstance(colour2, str) else (colour2 or _shade(c, 0.7))
    ct = rgb(top) if isinstance(top, str) else (top or c)
    ca = rgb(accent) if isinstance(accent, str) else (accent or _shade(c, 0.45))
    return Material(c, c2, ct, ca, pattern, scale, top_decal, front_decal, front)


@dataclasses.dataclass
class Box:
    lo: np.ndarray
    hi: np.ndarray
    material: Material
    station: str | None = None  # name of the station this box belongs to
    role: str = "decor"

    def to_json(self) -> dict:
        return {"lo": [round(float(v), 4) for v in self.lo], "hi": [round(float(v), 4) for v in self.hi],
                "station": self.station, "role": self.role, "material": self.material.to_json()}

    @classmethod
    def from_json(cls, d: dict) -> Box:
        return cls(np.asarray(d["lo"], np.float64), np.asarray(d["hi"], np.float64),
                   Material.from_json(d["material"]), d.get("station"), d.get("role", "decor"))


@dataclasses.dataclass
class Station:
    name: str
    kind: str
    colour: str  # colour name (captions)
    pattern: str
    footprint_lo: np.ndarray  # [2]
    footprint_hi: np.ndarray  # [2]
    height: float
    front: int  # index into FRONTS
    stand: np.ndarray  # [2] standing spot on the floor
    boxes: list[int]

    @property
    def centre(self) -> np.ndarray:
        return (self.footprint_lo + self.footprint_hi) / 2

    def facing_yaw(self) -> float:
        """Yaw of a person on the standing spot looking at the station."""
        n = FRONTS[self.front]
        return float(np.arctan2(-n[1], -n[0]))

    def to_json(self, head_z: float) -> dict:
        return {"kind": self.kind, "colour": self.colour, "rgb": [round(v, 4) for v in rgb(self.colour)],
                "pattern": self.pattern,
                "footprint": {"lo": [round(float(v), 4) for v in self.footprint_lo],
                              "hi": [round(float(v), 4) for v in self.footprint_hi]},
                "height": round(float(self.height), 4), "front": list(FRONTS[self.front]),
                "stand": [round(float(self.stand[0]), 4), round(float(self.stand[1]), 4), round(head_z, 4)],
                "boxes": list(self.boxes)}

    @classmethod
    def from_json(cls, name: str, d: dict) -> Station:
        return cls(name, d["kind"], d["colour"], d["pattern"], np.asarray(d["footprint"]["lo"], np.float64),
                   np.asarray(d["footprint"]["hi"], np.float64), float(d["height"]), FRONTS.index(tuple(d["front"])),
                   np.asarray(d["stand"][:2], np.float64), list(d["boxes"]))


@dataclasses.dataclass
class Kitchen:
    key: str  # "<university_name>/<physical_setting_uid>"
    index: int
    size: np.ndarray  # [Lx, Ly, H]
    layout: str
    wall_colour: str
    floor_look: tuple  # (pattern, colour, colour2)
    boxes: list[Box]
    stations: dict[str, Station]
    start: np.ndarray  # [2] where takes begin

    @property
    def floor_material(self) -> Material:
        p, c, c2 = self.floor_look
        return plain(c, pattern=p, colour2=c2, scale={"planks": 0.18, "tiles": 0.4, "dots": 0.12}.get(p, 0.45))

    @property
    def wall_material(self) -> Material:
        return plain(self.wall_colour)

    @property
    def ceiling_material(self) -> Material:
        return plain((0.95, 0.95, 0.93))

    def floor_words(self) -> str:
        return f"{FLOOR_WORDS[self.floor_look[0]]} {self.floor_look[1]}"

    # -- free space ----------------------------------------------------------

    def occupancy(self, resolution: float = GRID_RESOLUTION) -> np.ndarray:
        """Boolean free-space grid [ny, nx]; cell (j, i) has centre ((i+.5) r, (j+.5) r).

        A cell is occupied when its centre lies in the footprint of a box that
        reaches below 1.2 m (things one walks into; wall cabinets don't count).
        """
        nx = int(np.ceil(self.size[0] / resolution))
        ny = int(np.ceil(self.size[1] / resolution))
        xs = (np.arange(nx) + 0.5) * resolution
        ys = (np.arange(ny) + 0.5) * resolution
        free = np.ones((ny, nx), bool)
        for b in self.boxes:
            if b.lo[2] >= 1.2:
                continue
            mx = (xs >= b.lo[0]) & (xs <= b.hi[0])
            my = (ys >= b.lo[1]) & (ys <= b.hi[1])
            free[np.ix_(my, mx)] = False
        return free

    def walkable(self, resolution: float = GRID_RESOLUTION, radius: float = PERSON_RADIUS) -> np.ndarray:
        """Cells where a person's centre may be: free cells at least `radius` from obstacles and walls."""
        free = np.pad(self.occupancy(resolution), 1, constant_values=False)
        dist = ndimage.distance_transform_edt(free) * resolution
        return (dist >= radius)[1:-1, 1:-1]

    # -- serialisation -------------------------------------------------------

    def to_json(self, head_z: float = 1.6) -> dict:
        Lx, Ly, H = (float(v) for v in self.size)
        walls = [{"name": "south", "start": [0.0, 0.0], "end": [Lx, 0.0]},
                 {"name": "east", "start": [Lx, 0.0], "end": [Lx, Ly]},
                 {"name": "north", "start": [Lx, Ly], "end": [0.0, Ly]},
                 {"name": "west", "start": [0.0, Ly], "end": [0.0, 0.0]}]
        for w in walls:
            w.update(height=H, colour=self.wall_colour)
        occ = self.occupancy()
        return {
            "index": self.index, "layout": self.layout,
            "room": {"size": [round(v, 4) for v in (Lx, Ly, H)]},
            "walls": walls,
            "look": {"wall": self.wall_colour, "floor": list(self.floor_look)},
            "start": [round(float(v), 4) for v in self.start],
            "boxes": [b.to_json() for b in self.boxes],
            "stations": {name: s.to_json(head_z) for name, s in self.stations.items()},
            "occupancy": {"resolution": GRID_RESOLUTION, "origin": [0.0, 0.0], "shape": list(occ.shape),
                          "free": ".", "occupied": "#",
                          "rows": ["".join("." if v else "#" for v in row) for row in occ]},
        }

    @classmethod
    def from_json(cls, key: str, d: dict) -> Kitchen:
        try:
            return cls(key, int(d["index"]), np.asarray(d["room"]["size"], np.float64), d["layout"],
                       d["look"]["wall"], tuple(d["look"]["floor"]), [Box.from_json(b) for b in d["boxes"]],
                       {n: Station.from_json(n, s) for n, s in d["stations"].items()},
                       np.asarray(d["start"], np.float64))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"kitchen {key!r} in the ground-truth file is malformed: {e!r}") from e


# ---------------------------------------------------------------------------
# Generation.
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class _Frame:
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


def _wall_frames(Lx, Ly):
    return {"south": _Frame(np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), Lx, True),
            "north": _Frame(np.array([0.0, Ly]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), Lx, True),
            "west": _Frame(np.array([0.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), Ly, True),
            "east": _Frame(np.array([Lx, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), Ly, True)}


_UNIT_WIDTH = {"stove": (0.6, 0.8), "sink": (0.9, 1.1), "fridge": (0.7, 0.85), "cabinet": (0.6, 0.9),
               "counter": (1.0, 1.4), "microwave": (0.65, 0.8), "coffee_machine": (0.55, 0.7), "trash": (0.4, 0.45)}
_TALL = ("fridge", "cabinet")
BASE_DEPTH, BASE_HEIGHT = 0.6, 0.9


class _Builder:
    def __init__(self, rng, looks, H):
        self.rng, self.looks, self.H = rng, looks, H
        self.boxes: list[Box] = []
        self.stations: dict[str, Station] = {}

    def add(self, lo, hi, material, station=None, role="decor") -> int:
        self.boxes.append(Box(np.round(lo, 4), np.round(hi, 4), material, station, role))
        return len(self.boxes) - 1

    def base_material(self, front, top_decal="none", accent=None, top=None):
        lk = self.looks
        return plain(lk["cabinet_body"], front=front, top=top or lk["countertop"], front_decal="drawers",
                     top_decal=top_decal, accent=accent)

    def station_material(self, kind, front, **kw):
        lk = self.looks["stations"][kind]
        return plain(lk["colour"], front=front, pattern=lk["pattern"], colour2=lk["colour2"], scale=lk["scale"], **kw)

    def unit(self, fr: _Frame, kind: str, s0: float, w: float, decor_above: bool):
        """Places one unit of `kind` ([s0, s0+w] along frame `fr`); returns its station (or None)."""
        f, H, rng = fr.front, self.H, self.rng
        d, h = BASE_DEPTH, BASE_HEIGHT
        ids = []
        st_name = kind if kind != "filler" else None
        role = "body"
        height = h
        if kind == "filler":
            self.add(*fr.box(s0, s0 + w, 0, d, 0, h), self.base_material(f))
        elif kind == "stove":
            m = self.station_material("stove", f, top="black", accent=(0.82, 0.25, 0.1), top_decal="burners",
                                      front_decal="stove")
            ids.append(self.add(*fr.box(s0, s0 + w, 0, d, 0, h), m, st_name, role))
            if fr.on_wall and H > 2.3:
                hood = plain("steel", front=f, front_decal="hood", accent="dark grey")
                ids.append(self.add(*fr.box(s0 + 0.02, s0 + w - 0.02, 0, 0.5, 1.78, 2.02), hood, st_name, "hood"))
                ids.append(self.add(*fr.box(s0 + w / 2 - 0.14, s0 + w / 2 + 0.14, 0, 0.25, 2.02, H), hood, st_name,
                                    "hood"))
        elif kind == "sink":
            basin = self.looks["stations"]["sink"]["colour"]
            m = self.base_material(f, top_decal="basin", accent=rgb(basin))
            ids.append(self.add(*fr.box(s0, s0 + w, 0, d, 0, h), m, st_name, role))
            tap = plain("silver", front=f)
            c = s0 + w * 0.45
            ids.append(self.add(*fr.box(c - 0.02, c + 0.02, 0.04, 0.08, h, h + 0.32), tap, st_name, "faucet"))
            ids.append(self.add(*fr.box(c - 0.02, c + 0.02, 0.04, 0.26, h + 0.28, h + 0.32), tap, st_name, "faucet"))
        elif kind == "fridge":
            height = float(rng.uniform(1.8, 2.0))
            m = self.station_material("fridge", f, front_decal="fridge", accent="dark grey")
            ids.append(self.add(*fr.box(s0 + 0.01, s0 + w - 0.01, 0, 0.7, 0, height), m, st_name, role))
        elif kind == "cabinet":
            height = float(min(rng.uniform(2.0, 2.2), H - 0.05))
            m = self.station_material("cabinet", f, front_decal="cupboard", accent="silver")
            ids.append(self.add(*fr.box(s0 + 0.01, s0 + w - 0.01, 0, 0.55, 0, height), m, st_name, role))
        elif kind == "counter":
            board = ("oak", "pine", "walnut", "white")[rng.integers(4)]
            top = self.looks["stations"]["counter"]["colour"]
            m = self.base_material(f, top_decal="board", accent=rgb(board), top=top)
            ids.append(self.add(*fr.box(s0, s0 + w, 0, d, 0, h), m, st_name, role))
            # Vegetables and a bowl on the board: small objects that say "food prep".
            c = s0 + w * 0.45
            ids.append(self.add(*fr.box(c - 0.04, c + 0.04, 0.3, 0.38, h, h + 0.07), plain("red", front=f), st_name,
                                "food"))
            ids.append(self.add(*fr.box(c + 0.07, c + 0.33, 0.26, 0.31, h, h + 0.05), plain("green", front=f),
                                st_name, "food"))
            ids.append(self.add(*fr.box(s0 + w * 0.78 - 0.1, s0 + w * 0.78 + 0.1, 0.12, 0.32, h, h + 0.08),
                                plain(self.looks["bowl"], front=f), st_name, "food"))
        elif kind == "microwave":
            self.add(*fr.box(s0, s0 + w, 0, d, 0, h), self.base_material(f))
            m = self.station_material("microwave", f, front_decal="microwave", accent="black")
            ids.append(self.add(*fr.box(s0 + 0.08, s0 + w - 0.08, 0.05, 0.45, h, h + 0.32), m, st_name, role))
            height = h + 0.32
        elif kind == "coffee_machine":
            self.add(*fr.box(s0, s0 + w, 0, d, 0, h), self.base_material(f))
            m = self.station_material("coffee_machine", f, front_decal="coffee", accent="black")
            c = s0 + w / 2
            ids.append(self.add(*fr.box(c - 0.16, c + 0.16, 0.05, 0.4, h, h + 0.42), m, st_name, role))
            ids.append(self.add(*fr.box(c - 0.04, c + 0.04, 0.41, 0.49, h, h + 0.09), plain("white", front=f),
                                st_name, "cup"))
            height = h + 0.42
        elif kind == "trash":
            height = 0.65
            m = self.station_material("trash", f, front_decal="bin", accent="dark grey")
            ids.append(self.add(*fr.box(s0 + 0.03, s0 + w - 0.03, 0.04, 0.4, 0, height), m, st_name, role))
        else:
            raise ValueError(f"unknown unit kind {kind!r}")

        if decor_above and fr.on_wall and kind not in _TALL + ("stove", "trash") and H > 2.3:
            top = min(2.2, H - 0.1)
            self.add(*fr.box(s0 + 0.01, s0 + w - 0.01, 0, 0.35, 1.5, top),
                     plain(self.looks["cabinet_body"], front=f, front_decal="cupboard", accent="silver"))
        if st_name is None:
            return None
        depth = {"fridge": 0.7, "cabinet": 0.55, "trash": 0.4}.get(kind, d)
        gap = STAND_GAP.get(kind, DEFAULT_STAND_GAP)
        stand = fr.point(s0 + w / 2, depth + gap)
        lo, hi = fr.box(s0, s0 + w, 0, depth, 0, 0)
        lk = self.looks["stations"][kind]
        st = Station(st_name, kind, lk["colour"], lk["pattern"], lo[:2], hi[:2], height, f, np.round(stand, 4), ids)
        self.stations[st_name] = st
        return st

    def table(self, centre, long_x: bool, side: int):
        lk = self.looks["stations"]["table"]
        L, W = float(self.rng.uniform(1.1, 1.4)), float(self.rng.uniform(0.7, 0.85))
        sx, sy = (L, W) if long_x else (W, L)
        cx, cy = centre
        front = (2 if side > 0 else 3) if long_x else (0 if side > 0 else 1)
        m = plain(lk["colour"], front=front, pattern=lk["pattern"], colour2=lk["colour2"], scale=lk["scale"],
                  top_decal="plates", accent="white")
        ids = [self.add(np.array([cx - sx / 2, cy - sy / 2, 0.71]), np.array([cx + sx / 2, cy + sy / 2, 0.75]), m,
                        "table", "body")]
        leg = plain(lk["colour"], front=front)
        for ex in (-1, 1):
            for ey in (-1, 1):
                x, y = cx + ex * (sx / 2 - 0.06), cy + ey * (sy / 2 - 0.06)
                ids.append(self.add(np.array([x - 0.025, y - 0.025, 0.0]), np.array([x + 0.025, y + 0.025, 0.71]),
                                    leg, "table", "leg"))
        n = FRONTS[front]
        half = (sy if long_x else sx) / 2
        stand = np.array([cx, cy]) + np.array(n) * (half + DEFAULT_STAND_GAP)
        self.stations["table"] = Station("table", "table", lk["colour"], lk["pattern"],
                                         np.array([cx - sx / 2, cy - sy / 2]), np.array([cx + sx / 2, cy + sy / 2]),
                                         0.75, front, np.round(stand, 4), ids)


def _draw_looks(rng, index):
    """Per-kitchen colours and patterns; wall and floor cycle so neighbours differ."""
    looks = {
        "wall": WALL_COLOURS[(index * 5 + int(rng.integers(3))) % len(WALL_COLOURS)],
        "floor": FLOOR_LOOKS[(index * 7 + int(rng.integers(2))) % len(FLOOR_LOOKS)],
        "cabinet_body": CABINET_BODY[(index * 5 + int(rng.integers(len(CABINET_BODY)))) % len(CABINET_BODY)],
        "countertop": COUNTERTOPS[int(rng.integers(len(COUNTERTOPS)))],
        "bowl": ("white", "blue", "yellow", "orange")[int(rng.integers(4))],
        "stations": {},
    }
    for kind, options in KIND_COLOURS.items():
        colour = options[int(rng.integers(len(options)))]
        pattern = STATION_PATTERNS[int(rng.integers(len(STATION_PATTERNS)))] if rng.random() < 0.45 else "solid"
        c = rgb(colour)
        looks["stations"][kind] = {"colour": colour, "pattern": pattern, "scale": float(rng.uniform(0.08, 0.2)),
                                   "colour2": _shade(c, 0.55) if np.mean(c) > 0.45 else _shade(c, 2.2)}
    # The stove top is black; a black stove body would hide its shape.
    return looks


def _layout_runs(layout, Lx, Ly, rng):
    """Wall runs [(frame, s_start, s_end)] and an optional island frame for a layout."""
    fr = _wall_frames(Lx, Ly)
    c = BASE_DEPTH + 0.02  # a run starting in a corner leaves the corner to the other run
    island = None
    if layout == "L":
        runs = [(fr["south"], 0.0, Lx - 0.9), (fr["west"], c, Ly - 0.9)]
    elif layout == "U":
        runs = [(fr["south"], 0.0, Lx), (fr["west"], c, Ly - 0.9), (fr["east"], c, Ly - 0.9)]
    elif layout == "galley":
        runs = [(fr["south"], 0.0, Lx - 0.2), (fr["north"], 0.9, Lx)]
    elif layout in ("island", "L+island"):
        runs = [(fr["south"], 0.0, Lx)]
        if layout == "L+island":
            runs.append((fr["west"], c, Ly - 0.9))
        # The island's back at y_back, its front facing the south run across a 1.2 m aisle.
        x0 = (c + 1.1) if layout == "L+island" else 1.1
        length = Lx - x0 - 1.1
        y_back = BASE_DEPTH + 1.25 + 0.9
        island = _Frame(np.array([x0, y_back]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), length, False)
    else:
        raise ValueError(f"unknown layout {layout!r}")
    return runs, island


def _place_units(b: _Builder, runs, island, rng) -> bool:
    kinds = ["stove", "sink", "fridge", "cabinet", "counter", "microwave", "coffee_machine", "trash"]
    width = {k: float(np.round(rng.uniform(*_UNIT_WIDTH[k]), 2)) for k in kinds}
    assign = {i: [] for i in range(len(runs))}
    on_island = []
    if island is not None:
        pool = [k for k in ("counter", "sink", "stove") if width[k] + 0.3 < island.length]
        rng.shuffle(pool)
        on_island = pool[: int(rng.integers(1, 3))]
        if sum(width[k] for k in on_island) + 0.2 > island.length:
            on_island = on_island[:1]
    rest = [k for k in kinds if k not in on_island]
    rng.shuffle(rest)
    rest.sort(key=lambda k: k not in _TALL)  # tall units first so each gets a run end
    free = {i: e - s for i, (_, s, e) in enumerate(runs)}
    tall_count = {i: 0 for i in range(len(runs))}
    for k in rest:
        options = [i for i in free if free[i] >= width[k] and (k not in _TALL or tall_count[i] < 2)]
        if not options:
            return False
        # Prefer the emptier runs, with some randomness so layouts vary.
        weights = np.array([free[i] for i in options]) ** 2
        i = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        assign[i].append(k)
        free[i] -= width[k]
        tall_count[i] += k in _TALL

    for i, (fr, s_start, _) in enumerate(runs):
        units = assign[i]
        tall = [k for k in units if k in _TALL]
        short = [k for k in units if k not in _TALL]
        rng.shuffle(short)
        slack = free[i]
        # Fillers between units while slack allows; the rest is bare wall at the run end.
        seq = []
        for k in short:
            if slack > 0.5 and rng.random() < 0.4:
                fw = float(np.round(rng.uniform(0.3, min(0.7, slack - 0.1)), 2))
                seq.append(("filler", fw))
                slack -= fw
            seq.append((k, width[k]))
        if len(tall) == 2:
            seq = [(tall[0], width[tall[0]])] + seq + [(tall[1], width[tall[1]])]
        elif len(tall) == 1:
            seq = [(tall[0], width[tall[0]])] + seq if rng.random() < 0.5 else seq + [(tall[0], width[tall[0]])]
        # A run that starts in a corner stays there (cabinets meet in the corner).
        s = s_start if (s_start > 0 or rng.random() < 0.7) else float(np.round(rng.uniform(0, min(slack, 0.5)), 2))
        for k, w in seq:
            b.unit(fr, k, s, w, decor_above=rng.random() < 0.75)
            s += w
    if island is not None:
        total = sum(width[k] for k in on_island)
        s = float(np.round(rng.uniform(0, max(island.length - total, 0)), 2))
        for k in on_island:
            b.unit(island, k, s, width[k], decor_above=False)
            s += width[k]
        if s < island.length - 0.3:
            b.unit(island, "filler", s, min(island.length - s, 0.8), decor_above=False)
    return True


def _wall_features(b: _Builder, Lx, Ly, H, rng):
    """Backsplash bands behind runs, a window over the sink (or on a wall) and a door."""
    lk = b.looks
    tile = plain(lk["wall"], pattern="tiles", colour2=_shade(rgb(lk["wall"]), 0.75), scale=0.15)
    frames = _wall_frames(Lx, Ly)
    used = {name: [] for name in frames}
    for bx in b.boxes:
        if bx.lo[2] > 0.1:
            continue
        for name, fr in frames.items():
            q = np.dot((bx.lo[:2] + bx.hi[:2]) / 2 - fr.origin, fr.inward)
            if q < 0.8:
                s = sorted((np.dot(bx.lo[:2] - fr.origin, fr.along), np.dot(bx.hi[:2] - fr.origin, fr.along)))
                used[name].append(s)
    for name, spans in used.items():
        if spans:
            fr = frames[name]
            s0, s1 = min(s[0] for s in spans), max(s[1] for s in spans)
            tile = dataclasses.replace(tile, front=fr.front)
            b.add(*fr.box(s0, s1, 0, 0.012, BASE_HEIGHT, 1.5), tile)
    # A door in the first gap of at least a metre, a window on a wall without units.
    for name in ("north", "east", "west", "south"):
        fr = frames[name]
        spans = sorted(used[name])
        gaps, cur = [], 0.0
        for s0, s1 in spans:
            if s0 - cur > 1.0:
                gaps.append((cur, s0))
            cur = max(cur, s1)
        if fr.length - cur > 1.0:
            gaps.append((cur, fr.length))
        if gaps:
            g0, g1 = gaps[int(rng.integers(len(gaps)))]
            wmid = (g0 + g1) / 2
            door = plain("walnut" if rng.random() < 0.5 else "white", front=fr.front, front_decal="door",
                         accent="silver")
            b.add(*fr.box(wmid - 0.45, wmid + 0.45, 0, 0.03, 0, 2.05), door, None, "door")
            break
    for name in ("north", "west", "east", "south"):
        fr = frames[name]
        if not used[name] and fr.length > 2.0:
            mid = fr.length * float(rng.uniform(0.35, 0.65))
            win = plain("white", front=fr.front, front_decal="window", accent="light blue")
            b.add(*fr.box(mid - 0.6, mid + 0.6, 0, 0.02, 1.0, min(2.1, H - 0.2)), win, None, "window")
            break


def _place_table(b: _Builder, Lx, Ly, rng, walk_ok) -> bool:
    for _ in range(60):
        long_x = bool(rng.random() < 0.5)
        cx, cy = rng.uniform(0.8, Lx - 0.8), rng.uniform(0.8, Ly - 0.8)
        side = 1 if rng.random() < 0.5 else -1
        n_before = len(b.boxes)
        b.table((cx, cy), long_x, side)
        t = b.stations["table"]
        # The table needs an aisle round it: 0.75 m to every other floor box.
        ok = True
        for bx in b.boxes[:n_before]:
            if bx.lo[2] >= 1.2:
                continue
            gap = np.maximum(np.maximum(bx.lo[:2] - t.footprint_hi, t.footprint_lo - bx.hi[:2]), 0)
            if np.hypot(*gap) < 0.75:
                ok = False
                break
        margin = np.minimum(t.footprint_lo, np.array([Lx, Ly]) - t.footprint_hi)
        if ok and margin.min() >= 0.7 and walk_ok():
            return True
        del b.boxes[n_before:]
        del b.stations["table"]
    return False


def _all_spots_reachable(k: Kitchen) -> bool:
    """Every standing spot is walkable and all of them are in one connected walkable region."""
    walk = k.walkable()
    labels, _ = ndimage.label(walk)
    cells = []
    for st in k.stations.values():
        i, j = (st.stand / GRID_RESOLUTION).astype(int)
        if not (0 <= j < walk.shape[0] and 0 <= i < walk.shape[1]) or not walk[j, i]:
            return False
        cells.append(labels[j, i])
    return len(set(cells)) == 1


def make_kitchen(index: int, rng: np.random.Generator, university: str = "synth",
                 setting_uid: int | None = None) -> Kitchen:
    """Draws kitchen `index` (retries layouts until every standing spot is reachable)."""
    setting_uid = 1001 + index if setting_uid is None else setting_uid
    key = f"{university}/{setting_uid}"
    for _attempt in range(200):
        layout = LAYOUTS[(index + int(rng.integers(2)) * 2) % len(LAYOUTS)]
        Lx = float(np.round(rng.uniform(4.4, 6.8), 2))
        Ly = float(np.round(rng.uniform(3.8 if "island" not in layout else 4.6, 5.8), 2))
        H = float(np.round(rng.uniform(2.5, 2.8), 2))
        looks = _draw_looks(rng, index)
        b = _Builder(rng, looks, H)
        runs, island = _layout_runs(layout, Lx, Ly, rng)
        if island is not None and island.length < 1.2:
            continue
        if not _place_units(b, runs, island, rng):
            continue

        def make(Lx=Lx, Ly=Ly, H=H, layout=layout, looks=looks, b=b):
            return Kitchen(key, index, np.array([Lx, Ly, H]), layout, looks["wall"], looks["floor"], b.boxes,
                           b.stations, np.zeros(2))

        def reachable(make=make):
            return _all_spots_reachable(make())

        if not _place_table(b, Lx, Ly, rng, reachable):
            continue
        _wall_features(b, Lx, Ly, H, rng)
        k = make()
        if not reachable():
            continue
        # Takes start in the open floor: the walkable cell farthest from obstacles.
        walk = k.walkable()
        labels, _ = ndimage.label(walk)
        i, j = (k.stations["sink"].stand / GRID_RESOLUTION).astype(int)
        region = labels == labels[j, i]
        dist = ndimage.distance_transform_edt(region)
        j0, i0 = np.unravel_index(int(np.argmax(dist)), dist.shape)
        k.start = np.round((np.array([i0, j0]) + 0.5) * GRID_RESOLUTION, 4)
        return k
    raise RuntimeError(f"could not lay out kitchen {index} after 200 attempts")
