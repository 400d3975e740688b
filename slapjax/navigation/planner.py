"""Shortest paths on a grid's passable cells, and exact checks of the paths found.

Paths are shortest 8-connected paths (no corner cutting) found with
scipy.sparse.csgraph's Dijkstra; one run from the start gives the path to any
goal and the shortest path to the true region. Each path is then checked
exactly (shapely distances from the polyline to every box and the walls); a
collision is clearance below the robot radius.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from scipy import sparse
from scipy.sparse import csgraph

from slapjax.navigation.grid import Grid


@dataclasses.dataclass
class PlanResult:
    reachable: bool
    reason: str = ""  # why not, when not reachable
    path: np.ndarray | None = None  # [K, 2] cell centres from the start to the goal (world xy)
    length: float = float("inf")  # metres along the path
    goal: np.ndarray | None = None  # [2] the goal cell's centre


_STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))  # half of the 8 neighbours; edges are undirected


class Planner:
    """Shortest paths on a grid's passable cells (8-connected, no corner cutting)."""

    def __init__(self, grid: Grid):
        self.grid = grid
        ok = grid.passable
        ny, nx = ok.shape
        index = np.arange(ny * nx).reshape(ny, nx)
        rows, cols, weights = [], [], []
        for dj, di in _STEPS:
            # Pairs (a, a + (dj, di)) with both ends on the grid.
            a = (slice(0, ny - dj), slice(max(0, -di), nx - max(0, di)))
            b = (slice(dj, ny), slice(max(0, di), nx - max(0, -di)))
            edge = ok[a] & ok[b]
            if dj and di:
                # A diagonal step needs both cells it passes between.
                side1 = ok[(slice(0, ny - dj), b[1])]
                side2 = ok[(slice(dj, ny), a[1])]
                edge &= side1 & side2
            rows.append(index[a][edge])
            cols.append(index[b][edge])
            weights.append(np.full(int(edge.sum()), np.hypot(dj, di) * grid.resolution))
        rows, cols, weights = map(np.concatenate, (rows, cols, weights))
        self.graph = sparse.csr_matrix((weights, (rows, cols)), shape=(ny * nx, ny * nx))
        self._source = None  # (source node, distances [ny, nx], predecessors) of the last run

    def distances_from(self, start_xy) -> np.ndarray:
        """[ny, nx] path length from the start's cell to every cell (inf: unreachable)."""
        s = self.grid.cell(start_xy)
        if not self.grid.passable[s]:
            return np.full(self.grid.shape, np.inf)
        src = s[0] * self.grid.shape[1] + s[1]
        if self._source is None or self._source[0] != src:
            dist, pred = csgraph.dijkstra(
                self.graph, directed=False, indices=src, return_predecessors=True
            )
            self._source = (src, dist.reshape(self.grid.shape), pred)
        return self._source[1]

    def start_problem(self, start_xy) -> str:
        """Why a robot cannot start at `start_xy` ("" when it can)."""
        s = self.grid.cell(start_xy)
        if not self.grid.passable[s]:
            c = self.grid.clearance[s]
            if self.grid.blocked is not None and self.grid.blocked[s]:
                return f"start {np.round(start_xy, 3).tolist()} is inside the region to avoid"
            return (
                f"start {np.round(start_xy, 3).tolist()} is {c:.2f} m from an obstacle, under the "
                f"robot radius plus margin ({self.grid.radius + self.grid.margin:.2f} m)"
            )
        return ""

    def plan(self, start_xy, goal_xy) -> PlanResult:
        """Shortest path from the start's cell to the goal's cell, or why there is none."""
        problem = self.start_problem(start_xy)
        if problem:
            return PlanResult(False, problem)
        g = self.grid.cell(goal_xy)
        if not self.grid.passable[g]:
            why = (
                "inside the region to avoid"
                if (self.grid.blocked is not None and self.grid.blocked[g])
                else f"{self.grid.clearance[g]:.2f} m from an obstacle, under radius plus margin"
            )
            return PlanResult(False, f"goal {np.round(goal_xy, 3).tolist()} is {why}")
        dist = self.distances_from(start_xy)
        if not np.isfinite(dist[g]):
            return PlanResult(
                False, f"goal {np.round(goal_xy, 3).tolist()} is not connected to the start"
            )
        pred = self._source[2]
        nx = self.grid.shape[1]
        node, nodes = g[0] * nx + g[1], []
        while node >= 0:
            nodes.append(node)
            node = pred[node]
        cells = np.array(nodes[::-1])
        path = (np.stack([cells % nx, cells // nx], -1) + 0.5) * self.grid.resolution
        return PlanResult(True, "", path, float(dist[g]), self.grid.centre(g))

    def nearest_reachable(self, start_xy, target_xy, within: float = np.inf):
        """(cell centre [2], distance to target) of the reachable cell nearest `target_xy`.

        Only cells within `within` metres of the target count; None when there is none.
        """
        dist = self.distances_from(start_xy)
        reach = np.isfinite(dist)
        if not reach.any():
            return None
        d = np.linalg.norm(self.grid.centres() - np.asarray(target_xy, np.float64)[:2], axis=-1)
        d = np.where(reach & (d <= within), d, np.inf)
        k = np.unravel_index(int(np.argmin(d)), d.shape)
        return (self.grid.centre(k), float(d[k])) if np.isfinite(d[k]) else None

    def shortest_to_disc(self, start_xy, centre_xy, radius: float) -> float:
        """Length of the shortest path from the start to any cell within `radius` of a point."""
        dist = self.distances_from(start_xy)
        d = np.linalg.norm(self.grid.centres() - np.asarray(centre_xy, np.float64)[:2], axis=-1)
        inside = dist[d <= radius]
        return float(inside.min()) if inside.size else float("inf")


def path_clearance(path, grid: Grid) -> float:
    """Exact smallest distance from a polyline [K, 2] to the grid's boxes and walls (metres)."""
    path = np.asarray(path, np.float64)
    line = shapely.LineString(path) if len(path) > 1 else shapely.Point(path[0])
    walls = np.min(np.concatenate([path, grid.size[None] - path], -1))
    if len(grid.boxes) == 0:
        return float(walls)
    rects = shapely.box(grid.boxes[:, 0], grid.boxes[:, 1], grid.boxes[:, 2], grid.boxes[:, 3])
    return float(min(walls, np.min(shapely.distance(line, rects))))


def collides(path, grid: Grid) -> bool:
    """Whether a robot of the grid's radius following `path` touches an obstacle (exact),
    or whether the path leaves the inflated grid's passable cells."""
    if path_clearance(path, grid) < grid.radius - 1e-9:
        return True
    cells = np.floor(np.asarray(path) / grid.resolution).astype(int)
    return not bool((~grid.inflated)[cells[:, 1], cells[:, 0]].all())
