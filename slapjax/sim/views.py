"""Captioned views of the kitchens, for pretraining CLIP.

`sample_poses` draws camera poses like a person's: on a station's spot looking
at it (head height, pitched down, a little off-centre), or anywhere on the
walkable floor looking anywhere. `describe` writes the caption of a rendered
view from the renderer's station map: the stations covering at least
`MIN_FRACTION` of the image, largest first (at most three), each with its
colour, its place in the image (left / ahead / right) and words of its use,
then the wall colour and the floor. `captioned_views` does both.
"""

from __future__ import annotations

import numpy as np

from slapjax.sim import furniture, language, motion, render, world

MIN_FRACTION = 0.03


def sample_poses(
    kitchen: world.Kitchen, n: int, rng: np.random.Generator, station_fraction: float = 0.6
):
    """T_world_rgb [n, 4, 4]."""
    walk = kitchen.walkable()
    free = np.argwhere(walk)
    names = sorted(kitchen.stations)
    pos, yaw, pitch = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
    for i in range(n):
        if rng.random() < station_fraction:
            station = kitchen.stations[names[int(rng.integers(len(names)))]]
            normal = np.array(furniture.FRONTS[station.front], np.float64)
            lateral = np.array([-normal[1], normal[0]])
            pos[i, :2] = (
                station.stand
                + lateral * rng.uniform(-0.15, 0.15)
                + normal * rng.uniform(-0.05, 0.15)
            )
            yaw[i] = station.facing_yaw() + rng.normal(0, 0.35)
            pitch[i] = rng.uniform(0.2, 1.0)
        else:
            row, col = free[int(rng.integers(len(free)))]
            pos[i, :2] = (np.array([col, row]) + rng.uniform(0, 1, 2)) * world.GRID_RESOLUTION
            yaw[i] = rng.uniform(-np.pi, np.pi)
            pitch[i] = rng.uniform(0.1, 0.7)
        pos[i, 2] = rng.uniform(1.5, 1.75)
    roll = rng.normal(0, 0.03, n)
    T_world_rgb = np.zeros((n, 4, 4))
    T_world_rgb[:, :3, :3] = motion.camera_rotation(yaw, pitch, roll)
    T_world_rgb[:, :3, 3] = pos
    T_world_rgb[:, 3, 3] = 1
    return T_world_rgb


def stations_in_view(kitchen: world.Kitchen, station_map: np.ndarray):
    """[(kind, colour, where)] for the stations filling >= MIN_FRACTION of a view, largest first."""
    names = render.station_names(kitchen)
    width = station_map.shape[1]
    out = []
    for idx in np.unique(station_map):
        if idx < 0:
            continue
        mask = station_map == idx
        frac = mask.mean()
        if frac < MIN_FRACTION:
            continue
        centre_x = np.nonzero(mask)[1].mean() / width
        where = "left" if centre_x < 1 / 3 else ("right" if centre_x > 2 / 3 else "centre")
        station = kitchen.stations[names[int(idx)]]
        out.append((frac, station.kind, station.colour, where))
    out.sort(key=lambda seen: -seen[0])
    return [(kind, colour, where) for _, kind, colour, where in out]


def describe(
    kitchen: world.Kitchen, station_map: np.ndarray, rng: np.random.Generator | None = None
) -> str:
    """The caption of a view (canonical wording when `rng` is None)."""
    return language.caption(
        stations_in_view(kitchen, station_map), kitchen.wall_colour, kitchen.floor_words(), rng
    )


def captioned_views(
    kitchen: world.Kitchen,
    n: int,
    image_size: int,
    rng: np.random.Generator,
    *,
    variants: int = 0,
    station_fraction: float = 0.6,
):
    """(images uint8 [n, S, S, 3], canonical captions [n], training wordings [n][variants])."""
    T_world_rgb = sample_poses(kitchen, n, rng, station_fraction)
    # Render views that look the same way together: each batch then tests only the boxes in view.
    heading = np.arctan2(T_world_rgb[:, 1, 2], T_world_rgb[:, 0, 2])
    cell = np.floor(T_world_rgb[:, :2, 3] / 1.5) @ np.array([1.0, 100.0])
    order = np.lexsort((cell, np.round(heading / (np.pi / 4))))
    images = np.empty((n, image_size, image_size, 3), np.uint8)
    maps = np.empty((n, image_size, image_size), np.int16)
    images[order], maps[order] = render.render_frames(kitchen, T_world_rgb[order], image_size)
    canonical = [describe(kitchen, station_map) for station_map in maps]
    wordings = [
        [describe(kitchen, station_map, rng) for _ in range(variants)] for station_map in maps
    ]
    return images, canonical, wordings
