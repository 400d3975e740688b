"""Views a robot has: poses anywhere on a kitchen's free floor, rendered.

The demonstrations' images are views a person held while working at a
station (or, with `prepare --images all`, walking between them); a robot looks
from wherever it stands. `sample_poses` draws such poses: the camera centre
uniformly on the walkable floor (a person's centre fits there,
`Kitchen.walkable`) at least `min_distance` from every position to avoid (the
demonstrations' still positions), any heading, the camera at the given head
height, pitched down within the demonstrators' range (`PITCH_RANGE`), no roll
(a robot's camera is upright). `robot_views` renders them with the kitchens'
renderer (`render.render_frames`, every box tested, so that one compiled
program serves every kitchen), as navigation does.

Draws are deterministic: the stream is keyed by the seed and the kitchen's
name (crc32), so a kitchen's views do not depend on which other kitchens are
drawn.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from slapjax.sim import motion, render, world

# Head pitch (rad down) the synthetic demonstrators take: 0.3 walking, each station's
# working pitch (0.25-1.0, `motion`) +- 0.08 per visit +- 0.07 of nodding while there.
PITCH_RANGE = (0.1, 1.15)
MIN_DISTANCE = 1.0  # m from every demonstration still position


class NoFreeFloor(ValueError):
    """A kitchen has no walkable cell far enough from the positions to avoid."""


@dataclasses.dataclass(frozen=True)
class RobotViews:
    """Rendered views of one kitchen."""

    kitchen: str
    T_world_rgb: np.ndarray  # [N, 4, 4] upright camera (x right, y down, z forward)
    images: np.ndarray  # uint8 [N, S, S, 3]

    @property
    def position(self) -> np.ndarray:
        """[N, 3] camera centres: the views' egocentric origins (`geometry.ego_frame`)."""
        return self.T_world_rgb[:, :3, 3]


def view_rng(seed: int, kitchen_key: str) -> np.random.Generator:
    """The stream of one kitchen's views (crc32: str hashes are salted per process)."""
    return np.random.default_rng([int(seed), zlib.crc32(kitchen_key.encode())])


def free_cells(kitchen: world.Kitchen, avoid_xy, min_distance: float = MIN_DISTANCE):
    """Centres [M, 2] of the walkable cells at least `min_distance` from every avoid point."""
    res = world.GRID_RESOLUTION
    rows, cols = np.nonzero(kitchen.walkable(res))
    centres = (np.stack([cols, rows], -1) + 0.5) * res
    avoid = np.asarray(avoid_xy, np.float64).reshape(-1, 2)
    if len(avoid):
        # Chunked: a kitchen has ~10^4 cells and the demonstrations ~10^3 still frames.
        far = np.ones(len(centres), bool)
        for i in range(0, len(avoid), 256):
            d = np.linalg.norm(centres[:, None] - avoid[None, i : i + 256], axis=-1)
            far &= d.min(1) >= min_distance
        centres = centres[far]
    return centres


def sample_poses(
    kitchen: world.Kitchen,
    n: int,
    rng: np.random.Generator,
    *,
    height: float,
    avoid_xy=(),
    min_distance: float = MIN_DISTANCE,
    pitch_range: tuple[float, float] = PITCH_RANGE,
) -> np.ndarray:
    """T_world_rgb [n, 4, 4]: n poses on the free floor (module docstring).

    Distinct cells while there are n of them; the centre is uniform within its cell, whose
    centre is half a cell's diagonal further away, so every pose keeps `min_distance`.
    """
    half = world.GRID_RESOLUTION / 2
    cells = free_cells(kitchen, avoid_xy, min_distance + half * np.sqrt(2))
    if not len(cells):
        raise NoFreeFloor(
            f"kitchen {kitchen.key}: no walkable floor {min_distance:g} m from the "
            f"{len(np.asarray(avoid_xy).reshape(-1, 2))} positions to avoid"
        )
    pick = rng.choice(len(cells), size=n, replace=n > len(cells))
    xy = cells[pick] + rng.uniform(-half, half, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    pitch = rng.uniform(*pitch_range, n)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = motion.camera_rotation(yaw, pitch, 0.0)
    T[:, :2, 3] = xy
    T[:, 2, 3] = height
    T[:, 3, 3] = 1.0
    return T


def robot_views(
    kitchen: world.Kitchen,
    n: int,
    image_size: int,
    *,
    seed: int,
    height: float,
    avoid_xy=(),
    min_distance: float = MIN_DISTANCE,
) -> RobotViews:
    """n rendered robot views of `kitchen`, drawn from `view_rng(seed, kitchen.key)`."""
    T = sample_poses(
        kitchen,
        n,
        view_rng(seed, kitchen.key),
        height=height,
        avoid_xy=avoid_xy,
        min_distance=min_distance,
    )
    # Unculled: every kitchen of one table size renders with one compiled program.
    images, _ = render.render_frames(kitchen, T, image_size, cull=False)
    return RobotViews(kitchen.key, T, images)
