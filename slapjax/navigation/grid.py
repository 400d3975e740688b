"""The occupancy grid: which cells a robot's centre may stand on.

Obstacles are the boxes a robot can run into (every box reaching below 1.2 m,
as `Kitchen.occupancy` counts them: stations, fillers, the table) and the
walls. A cell is passable when its centre is at least `radius + margin` from
every obstacle, measured exactly against the boxes' rectangles, not against
rasterised cells; `margin` is half a diagonal step, so the straight segment
between two passable neighbours keeps at least `radius` of clearance (the
distance to a convex box shrinks by at most half a segment's length between
its ends).

A task obstacle (`slapjax.obstacles`) can be passed as a region to avoid
(`Grid.avoiding`): the cells within `radius + margin` of it are blocked.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from slapjax.sim.draw import FLOOR_BOX_TOP

ROBOT_RADIUS = 0.25  # m; the synthetic person's radius, a little under a Fetch base's


class NavigationError(ValueError):
    """Navigation cannot run as asked; the message says what to change."""


@dataclasses.dataclass
class Grid:
    """Cells of a rectangular room [0, Lx] x [0, Ly]; cell (j, i) has centre ((i+.5)r, (j+.5)r)."""

    size: np.ndarray  # [2] room extent (Lx, Ly), metres
    boxes: np.ndarray  # [N, 4] obstacle rectangles (x0, y0, x1, y1)
    resolution: float
    radius: float  # robot footprint radius
    # [ny, nx] exact distance from each cell centre to the nearest obstacle or wall
    clearance: np.ndarray
    blocked: np.ndarray | None = None  # [ny, nx] extra blocked cells (a region to avoid)

    @property
    def margin(self) -> float:
        # Half a diagonal step: see the module docstring.
        return self.resolution * np.sqrt(2) / 2

    @property
    def shape(self) -> tuple[int, int]:
        return self.clearance.shape

    @property
    def occupied(self) -> np.ndarray:
        """Cells whose centre lies inside an obstacle (the un-inflated grid)."""
        return self.clearance <= 0

    @property
    def inflated(self) -> np.ndarray:
        """Cells within `radius + margin` of an obstacle or wall (`blocked` not counted)."""
        return ~(self.clearance >= self.radius + self.margin)

    @property
    def passable(self) -> np.ndarray:
        """Cells a robot centre may occupy: obstacles grown by radius + margin, less `blocked`."""
        ok = self.clearance >= self.radius + self.margin
        return ok if self.blocked is None else ok & ~self.blocked

    def centres(self) -> np.ndarray:
        """[ny, nx, 2] cell centres (x, y)."""
        ny, nx = self.shape
        xs = (np.arange(nx) + 0.5) * self.resolution
        ys = (np.arange(ny) + 0.5) * self.resolution
        return np.stack(np.meshgrid(xs, ys), -1)

    def cell(self, xy) -> tuple[int, int]:
        """(j, i) of the cell holding point xy (clipped to the grid)."""
        ny, nx = self.shape
        i = int(np.clip(np.floor(xy[0] / self.resolution), 0, nx - 1))
        j = int(np.clip(np.floor(xy[1] / self.resolution), 0, ny - 1))
        return j, i

    def centre(self, cell) -> np.ndarray:
        return (np.array([cell[1], cell[0]], np.float64) + 0.5) * self.resolution

    def avoiding(self, region) -> Grid:
        """This grid with cells within `radius + margin` of `region` (shapely, world) blocked."""
        keep_out = shapely.buffer(region, self.radius + self.margin)
        pts = shapely.points(self.centres().reshape(-1, 2))
        inside = np.asarray(shapely.covers(keep_out, pts), bool).reshape(self.shape)
        blocked = inside if self.blocked is None else (self.blocked | inside)
        return dataclasses.replace(self, blocked=blocked)


def _clearance(size, boxes, resolution) -> np.ndarray:
    """Exact distance from every cell centre to the nearest box rectangle or wall (0 inside)."""
    Lx, Ly = float(size[0]), float(size[1])
    nx, ny = int(np.ceil(Lx / resolution - 1e-9)), int(np.ceil(Ly / resolution - 1e-9))
    x = (np.arange(nx) + 0.5) * resolution
    y = (np.arange(ny) + 0.5) * resolution
    X, Y = np.meshgrid(x, y)
    d = np.minimum(np.minimum(X, Lx - X), np.minimum(Y, Ly - Y))
    for x0, y0, x1, y1 in np.asarray(boxes, np.float64).reshape(-1, 4):
        dx = np.maximum(np.maximum(x0 - X, X - x1), 0)
        dy = np.maximum(np.maximum(y0 - Y, Y - y1), 0)
        d = np.minimum(d, np.hypot(dx, dy))
    return np.maximum(d, 0)


def grid_from_boxes(size, boxes, resolution: float = 0.05, radius: float = ROBOT_RADIUS) -> Grid:
    """A grid for a room of `size` (Lx, Ly) with rectangular obstacles [N, 4] (x0, y0, x1, y1)."""
    size = np.asarray(size, np.float64)[:2]
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if np.any(size <= 0) or resolution <= 0 or radius < 0:
        raise NavigationError(f"bad grid: size={size}, resolution={resolution}, radius={radius}")
    return Grid(size, boxes, float(resolution), float(radius), _clearance(size, boxes, resolution))


def grid_from_occupancy(occupied, resolution: float, radius: float = ROBOT_RADIUS) -> Grid:
    """A grid from a hand-made bool occupancy [ny, nx]; each occupied cell is a square obstacle."""
    occ = np.asarray(occupied, bool)
    ny, nx = occ.shape
    j, i = np.nonzero(occ)
    boxes = np.stack([i, j, i + 1, j + 1], -1).astype(np.float64) * resolution
    return grid_from_boxes((nx * resolution, ny * resolution), boxes, resolution, radius)


def grid_from_kitchen(kitchen, resolution: float = 0.05, radius: float = ROBOT_RADIUS) -> Grid:
    """The grid of a `slapjax.sim.world.Kitchen` (its floor boxes and walls)."""
    boxes = [[b.lo[0], b.lo[1], b.hi[0], b.hi[1]] for b in kitchen.boxes if b.lo[2] < FLOOR_BOX_TOP]
    return grid_from_boxes(kitchen.size[:2], boxes, resolution, radius)
