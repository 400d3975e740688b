"""What kitchens are made of: looks, materials, boxes and stations.

Looks are named colours (`COLOURS`; captions use the names), side patterns,
and decals drawn on a box's top (burners, a basin, a cutting board, plates)
or front (a stove's knobs and oven window, fridge and cupboard doors, drawers,
a window, a door). A box's `Material` holds its side, pattern, top and decal
colours and which of the four `FRONTS` its front faces. A `Box` is an
axis-aligned box in the room; a `Station` is the place keysteps of one kind
happen, made of boxes, with a standing spot in front of it. `draw_looks`
draws a kitchen's colours and patterns, so that kitchens are told apart by
sight.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# ---------------------------------------------------------------------------
# Looks.
# ---------------------------------------------------------------------------

PATTERNS = ("solid", "hstripes", "vstripes", "checker", "dots", "tiles", "planks", "diagonal")
TOP_DECALS = ("none", "burners", "basin", "board", "plates")
FRONT_DECALS = (
    "none",
    "stove",
    "fridge",
    "microwave",
    "cupboard",
    "drawers",
    "coffee",
    "bin",
    "window",
    "door",
    "hood",
)
# Front directions: the outward normal of a box's front face.
FRONTS = ((1, 0), (-1, 0), (0, 1), (0, -1))

COLOURS = {
    "white": (0.92, 0.92, 0.9),
    "cream": (0.93, 0.88, 0.74),
    "black": (0.12, 0.12, 0.13),
    "steel": (0.66, 0.68, 0.7),
    "silver": (0.78, 0.79, 0.8),
    "grey": (0.5, 0.5, 0.52),
    "dark grey": (0.3, 0.3, 0.32),
    "red": (0.78, 0.14, 0.12),
    "maroon": (0.45, 0.1, 0.13),
    "orange": (0.92, 0.5, 0.15),
    "yellow": (0.95, 0.8, 0.2),
    "green": (0.2, 0.58, 0.28),
    "olive": (0.45, 0.47, 0.2),
    "sage": (0.62, 0.7, 0.55),
    "mint": (0.7, 0.9, 0.78),
    "teal": (0.1, 0.5, 0.52),
    "light blue": (0.6, 0.78, 0.92),
    "blue": (0.18, 0.35, 0.75),
    "navy": (0.12, 0.17, 0.38),
    "lavender": (0.75, 0.7, 0.88),
    "purple": (0.45, 0.25, 0.6),
    "pink": (0.94, 0.7, 0.75),
    "peach": (0.96, 0.78, 0.62),
    "beige": (0.85, 0.78, 0.64),
    "oak": (0.72, 0.55, 0.33),
    "walnut": (0.42, 0.28, 0.17),
    "pine": (0.85, 0.7, 0.45),
    "terracotta": (0.72, 0.38, 0.25),
    "brown": (0.45, 0.3, 0.2),
}

WALL_COLOURS = (
    "cream",
    "mint",
    "light blue",
    "pink",
    "yellow",
    "grey",
    "lavender",
    "peach",
    "white",
    "sage",
    "beige",
    "teal",
)
FLOOR_LOOKS = (
    ("checker", "black", "white"),
    ("tiles", "beige", "grey"),
    ("planks", "oak", "walnut"),
    ("checker", "terracotta", "cream"),
    ("solid", "dark grey", "grey"),
    ("tiles", "white", "dark grey"),
    ("planks", "pine", "brown"),
    ("diagonal", "blue", "white"),
    ("checker", "green", "cream"),
    ("tiles", "terracotta", "beige"),
    ("planks", "walnut", "black"),
    ("dots", "grey", "white"),
)
FLOOR_WORDS = {
    "checker": "checkered",
    "tiles": "tiled",
    "planks": "wooden",
    "solid": "plain",
    "diagonal": "striped",
    "dots": "speckled",
}
CABINET_BODY = (
    "white",
    "navy",
    "sage",
    "oak",
    "walnut",
    "grey",
    "black",
    "red",
    "teal",
    "yellow",
    "cream",
    "olive",
)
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


def rgb(name: str) -> tuple[float, float, float]:
    return COLOURS[name]


def shade(colour, factor):
    """An RGB colour scaled by `factor`, clipped to [0, 1]."""
    return tuple(float(np.clip(v * factor, 0, 1)) for v in colour)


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
        out = dataclasses.asdict(self)
        for key in _COLOUR_FIELDS:
            out[key] = [round(float(v), 4) for v in out[key]]
        out["scale"] = round(float(self.scale), 4)
        return out

    @classmethod
    def from_json(cls, data: dict) -> Material:
        return cls(**{**data, **{key: tuple(data[key]) for key in _COLOUR_FIELDS}})


_COLOUR_FIELDS = ("rgb", "rgb2", "rgb_top", "accent")


def plain(
    colour,
    front=2,
    pattern="solid",
    colour2=None,
    scale=0.2,
    top=None,
    accent=None,
    top_decal="none",
    front_decal="none",
) -> Material:
    """A material from colour names (or RGB tuples); unset colours derive from `colour`."""
    side = rgb(colour) if isinstance(colour, str) else colour
    second = rgb(colour2) if isinstance(colour2, str) else (colour2 or shade(side, 0.7))
    top_rgb = rgb(top) if isinstance(top, str) else (top or side)
    accent_rgb = rgb(accent) if isinstance(accent, str) else (accent or shade(side, 0.45))
    return Material(
        side, second, top_rgb, accent_rgb, pattern, scale, top_decal, front_decal, front
    )


@dataclasses.dataclass
class Box:
    lo: np.ndarray
    hi: np.ndarray
    material: Material
    station: str | None = None  # name of the station this box belongs to
    role: str = "decor"

    def to_json(self) -> dict:
        return {
            "lo": [round(float(v), 4) for v in self.lo],
            "hi": [round(float(v), 4) for v in self.hi],
            "station": self.station,
            "role": self.role,
            "material": self.material.to_json(),
        }

    @classmethod
    def from_json(cls, data: dict) -> Box:
        return cls(
            np.asarray(data["lo"], np.float64),
            np.asarray(data["hi"], np.float64),
            Material.from_json(data["material"]),
            data.get("station"),
            data.get("role", "decor"),
        )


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
        normal = FRONTS[self.front]
        return float(np.arctan2(-normal[1], -normal[0]))

    def to_json(self, head_z: float) -> dict:
        return {
            "kind": self.kind,
            "colour": self.colour,
            "rgb": [round(v, 4) for v in rgb(self.colour)],
            "pattern": self.pattern,
            "footprint": {
                "lo": [round(float(v), 4) for v in self.footprint_lo],
                "hi": [round(float(v), 4) for v in self.footprint_hi],
            },
            "height": round(float(self.height), 4),
            "front": list(FRONTS[self.front]),
            "stand": [
                round(float(self.stand[0]), 4),
                round(float(self.stand[1]), 4),
                round(head_z, 4),
            ],
            "boxes": list(self.boxes),
        }

    @classmethod
    def from_json(cls, name: str, data: dict) -> Station:
        return cls(
            name,
            data["kind"],
            data["colour"],
            data["pattern"],
            np.asarray(data["footprint"]["lo"], np.float64),
            np.asarray(data["footprint"]["hi"], np.float64),
            float(data["height"]),
            FRONTS.index(tuple(data["front"])),
            np.asarray(data["stand"][:2], np.float64),
            list(data["boxes"]),
        )


def draw_looks(rng, index):
    """Per-kitchen colours and patterns; wall and floor cycle so neighbours differ."""
    looks = {
        "wall": WALL_COLOURS[(index * 5 + int(rng.integers(3))) % len(WALL_COLOURS)],
        "floor": FLOOR_LOOKS[(index * 7 + int(rng.integers(2))) % len(FLOOR_LOOKS)],
        "cabinet_body": CABINET_BODY[
            (index * 5 + int(rng.integers(len(CABINET_BODY)))) % len(CABINET_BODY)
        ],
        "countertop": COUNTERTOPS[int(rng.integers(len(COUNTERTOPS)))],
        "bowl": ("white", "blue", "yellow", "orange")[int(rng.integers(4))],
        "stations": {},
    }
    for kind, options in KIND_COLOURS.items():
        colour = options[int(rng.integers(len(options)))]
        pattern = (
            STATION_PATTERNS[int(rng.integers(len(STATION_PATTERNS)))]
            if rng.random() < 0.45
            else "solid"
        )
        side = rgb(colour)
        looks["stations"][kind] = {
            "colour": colour,
            "pattern": pattern,
            "scale": float(rng.uniform(0.08, 0.2)),
            "colour2": shade(side, 0.55) if np.mean(side) > 0.45 else shade(side, 2.2),
        }
    # The stove top is black; a black stove body would hide its shape.
    return looks
