"""Kitchens: rooms of axis-aligned boxes with stations, looks and free space.

A kitchen is a rectangular room [0, Lx] x [0, Ly] x [0, H] (metres, +z up)
holding boxes. Each box carries a `Material` (side colour and pattern, top
colour, decals such as burners or a fridge door, and which way its front
faces) and, when it belongs to a station, that station's name. Stations are
the places keysteps happen (one per kind: stove, sink, fridge, counter,
cabinet, table, microwave, coffee machine, trash bin); each has a standing
spot on the floor in front of it. The parts and their looks are in
`slapjax.sim.furniture`; how units, the table, doors and windows are placed
(several layouts: L, U, galley, one wall plus an island, L plus an island) is
in `slapjax.sim.layout`; `make_kitchen` here draws a whole kitchen.

`Kitchen.to_json` / `Kitchen.from_json` round-trip everything the renderer and
the ground-truth file need.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from slapjax.sim.furniture import FLOOR_WORDS, Box, Material, Station, draw_looks, plain
from slapjax.sim.layout import (
    LAYOUTS,
    Builder,
    add_wall_features,
    layout_runs,
    place_table,
    place_units,
)

# Person clearance (metres) and the free-space grid's cell size.
PERSON_RADIUS = 0.25
GRID_RESOLUTION = 0.05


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
        pattern, colour, colour2 = self.floor_look
        return plain(
            colour,
            pattern=pattern,
            colour2=colour2,
            scale={"planks": 0.18, "tiles": 0.4, "dots": 0.12}.get(pattern, 0.45),
        )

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
        for box in self.boxes:
            if box.lo[2] >= 1.2:
                continue
            mx = (xs >= box.lo[0]) & (xs <= box.hi[0])
            my = (ys >= box.lo[1]) & (ys <= box.hi[1])
            free[np.ix_(my, mx)] = False
        return free

    def walkable(
        self, resolution: float = GRID_RESOLUTION, radius: float = PERSON_RADIUS
    ) -> np.ndarray:
        """Cells where a person's centre may be: at least `radius` from obstacles and walls."""
        free = np.pad(self.occupancy(resolution), 1, constant_values=False)
        dist = ndimage.distance_transform_edt(free) * resolution
        return (dist >= radius)[1:-1, 1:-1]

    # -- serialisation -------------------------------------------------------

    def to_json(self, head_z: float = 1.6) -> dict:
        Lx, Ly, H = (float(v) for v in self.size)
        walls = [
            {"name": "south", "start": [0.0, 0.0], "end": [Lx, 0.0]},
            {"name": "east", "start": [Lx, 0.0], "end": [Lx, Ly]},
            {"name": "north", "start": [Lx, Ly], "end": [0.0, Ly]},
            {"name": "west", "start": [0.0, Ly], "end": [0.0, 0.0]},
        ]
        for wall in walls:
            wall.update(height=H, colour=self.wall_colour)
        occ = self.occupancy()
        return {
            "index": self.index,
            "layout": self.layout,
            "room": {"size": [round(v, 4) for v in (Lx, Ly, H)]},
            "walls": walls,
            "look": {"wall": self.wall_colour, "floor": list(self.floor_look)},
            "start": [round(float(v), 4) for v in self.start],
            "boxes": [box.to_json() for box in self.boxes],
            "stations": {name: st.to_json(head_z) for name, st in self.stations.items()},
            "occupancy": {
                "resolution": GRID_RESOLUTION,
                "origin": [0.0, 0.0],
                "shape": list(occ.shape),
                "free": ".",
                "occupied": "#",
                "rows": ["".join("." if v else "#" for v in row) for row in occ],
            },
        }

    @classmethod
    def from_json(cls, key: str, data: dict) -> Kitchen:
        try:
            return cls(
                key,
                int(data["index"]),
                np.asarray(data["room"]["size"], np.float64),
                data["layout"],
                data["look"]["wall"],
                tuple(data["look"]["floor"]),
                [Box.from_json(box) for box in data["boxes"]],
                {name: Station.from_json(name, st) for name, st in data["stations"].items()},
                np.asarray(data["start"], np.float64),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"kitchen {key!r} in the ground-truth file is malformed: {e!r}") from e


# ---------------------------------------------------------------------------
# Generation.
# ---------------------------------------------------------------------------


def _all_spots_reachable(kitchen: Kitchen) -> bool:
    """Every standing spot is walkable and all of them are in one connected walkable region."""
    walk = kitchen.walkable()
    labels, _ = ndimage.label(walk)
    cells = []
    for station in kitchen.stations.values():
        i, j = (station.stand / GRID_RESOLUTION).astype(int)
        if not (0 <= j < walk.shape[0] and 0 <= i < walk.shape[1]) or not walk[j, i]:
            return False
        cells.append(labels[j, i])
    return len(set(cells)) == 1


def make_kitchen(
    index: int, rng: np.random.Generator, university: str = "synth", setting_uid: int | None = None
) -> Kitchen:
    """Draws kitchen `index` (retries layouts until every standing spot is reachable)."""
    setting_uid = 1001 + index if setting_uid is None else setting_uid
    key = f"{university}/{setting_uid}"
    for _attempt in range(200):
        layout = LAYOUTS[(index + int(rng.integers(2)) * 2) % len(LAYOUTS)]
        Lx = float(np.round(rng.uniform(4.4, 6.8), 2))
        Ly = float(np.round(rng.uniform(3.8 if "island" not in layout else 4.6, 5.8), 2))
        H = float(np.round(rng.uniform(2.5, 2.8), 2))
        looks = draw_looks(rng, index)
        builder = Builder(rng, looks, H)
        runs, island = layout_runs(layout, Lx, Ly, rng)
        if island is not None and island.length < 1.2:
            continue
        if not place_units(builder, runs, island, rng):
            continue

        def make(Lx=Lx, Ly=Ly, H=H, layout=layout, looks=looks, builder=builder):
            return Kitchen(
                key,
                index,
                np.array([Lx, Ly, H]),
                layout,
                looks["wall"],
                looks["floor"],
                builder.boxes,
                builder.stations,
                np.zeros(2),
            )

        def reachable(make=make):
            return _all_spots_reachable(make())

        if not place_table(builder, Lx, Ly, rng, reachable):
            continue
        add_wall_features(builder, Lx, Ly, H, rng)
        kitchen = make()
        if not reachable():
            continue
        # Takes start in the open floor: the walkable cell farthest from obstacles.
        walk = kitchen.walkable()
        labels, _ = ndimage.label(walk)
        i, j = (kitchen.stations["sink"].stand / GRID_RESOLUTION).astype(int)
        region = labels == labels[j, i]
        dist = ndimage.distance_transform_edt(region)
        j0, i0 = np.unravel_index(int(np.argmax(dist)), dist.shape)
        kitchen.start = np.round((np.array([i0, j0]) + 0.5) * GRID_RESOLUTION, 4)
        return kitchen
    raise RuntimeError(f"could not lay out kitchen {index} after 200 attempts")
