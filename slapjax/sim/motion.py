"""A person doing an activity: head poses over time and the keystep segments.

The person starts in the open floor, then for each keystep walks (shortest
path on the walkable grid, shortcut and smoothed) to the keystep's station and
stands on its spot while working: still (a centimetre of sway, well under
0.1 m/s), head pitched down at what the station needs (a countertop, a fridge
shelf), slowly looking around with a little roll. Walking is clearly faster
(0.8-1.1 m/s peak) with a step bob. Consecutive keysteps at one station share
one stand.

Everything is sampled on a fine internal clock (`RATE` Hz): camera centre,
yaw, pitch, roll; `camera_poses(t)` interpolates them at any times. Keystep
segments cover only the standing time (minus a margin at both ends), so a
task's still frames lie on its station's spot.

`draw_steps` picks the keysteps and where each is done: a two-station keystep
(`language.TWO_STATIONS`) is usually done at both of its stations, at two
stands with other steps between them, so its still frames form two clusters
(its region is a two-mode mixture); otherwise at either one.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq

import numpy as np
from scipy import ndimage

from slapjax.sim import furniture, language, world

RATE = 200.0  # Hz, the internal clock
SEGMENT_MARGIN = 0.25  # s trimmed from each end of a stand to make its segments
BOTH_STATIONS_P = 0.85  # a drawn two-station keystep is done at both stations this often

# Head pitch (radians, down) while working at each kind of station.
_PITCH = {
    "stove": 0.85,
    "sink": 0.85,
    "counter": 0.9,
    "fridge": 0.3,
    "cabinet": 0.25,
    "table": 0.8,
    "microwave": 0.5,
    "coffee_machine": 0.6,
    "trash": 1.0,
}


def camera_rotation(yaw, pitch, roll) -> np.ndarray:
    """R_world_cam [..., 3, 3] of an upright camera (x right, y down, z forward).

    yaw: heading from world +x towards +y; pitch: positive looks down; roll:
    positive turns the image clockwise (the camera's x axis dips).
    """
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (yaw, pitch, roll)))
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    forward = np.stack([cp * cy, cp * sy, -sp], -1)
    right = np.stack([sy, -cy, np.zeros_like(yaw)], -1)
    down = np.cross(forward, right)
    # Roll turns the image's right and down axes about the optical axis.
    cr, sr = np.cos(roll)[..., None], np.sin(roll)[..., None]
    rolled_right = cr * right + sr * down
    rolled_down = -sr * right + cr * down
    return np.stack([rolled_right, rolled_down, forward], -1)


@dataclasses.dataclass
class Step:
    keystep: language.Keystep
    station: str
    step_id: int  # the keystep's id within its activity's taxonomy


@dataclasses.dataclass
class Plan:
    t: np.ndarray  # [K] seconds from the first video frame
    pos: np.ndarray  # [K, 3] camera centre
    yaw: np.ndarray  # [K] unwrapped
    pitch: np.ndarray  # [K]
    roll: np.ndarray  # [K]
    segments: list  # (start_s, end_s, Step)
    stands: list  # (start_s, end_s, station, spot [2])
    head_height: float

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def sample(self, times):
        """(position [N, 3], yaw, pitch, roll [N]) at `times` (clamped to the plan)."""
        times = np.clip(np.asarray(times, np.float64), self.t[0], self.t[-1])
        pos = np.stack([np.interp(times, self.t, self.pos[:, i]) for i in range(3)], -1)
        return (
            pos,
            np.interp(times, self.t, self.yaw),
            np.interp(times, self.t, self.pitch),
            np.interp(times, self.t, self.roll),
        )

    def camera_poses(self, times) -> np.ndarray:
        """T_world_rgb [N, 4, 4] at `times`."""
        pos, yaw, pitch, roll = self.sample(times)
        T_world_rgb = np.zeros((len(pos), 4, 4))
        T_world_rgb[:, :3, :3] = camera_rotation(yaw, pitch, roll)
        T_world_rgb[:, :3, 3] = pos
        T_world_rgb[:, 3, 3] = 1.0
        return T_world_rgb


# ---------------------------------------------------------------------------
# Paths on the walkable grid.
# ---------------------------------------------------------------------------


def _cell(p, res):
    return int(p[1] // res), int(p[0] // res)


def _nearest_walkable(walk, cell):
    if walk[cell]:
        return cell
    dist, (iy, ix) = ndimage.distance_transform_edt(~walk, return_indices=True)
    return int(iy[cell]), int(ix[cell])


def _astar(walk, start, goal):
    """8-connected A* on a boolean grid; returns the list of cells from start to goal."""
    ny, nx = walk.shape
    steps = [
        (-1, 0, 1.0),
        (1, 0, 1.0),
        (0, -1, 1.0),
        (0, 1, 1.0),
        (-1, -1, 1.4142),
        (-1, 1, 1.4142),
        (1, -1, 1.4142),
        (1, 1, 1.4142),
    ]
    # A*'s h (straight-line distance to the goal) and g (cost so far).
    h = lambda cell: np.hypot(cell[0] - goal[0], cell[1] - goal[1])
    best = {start: 0.0}
    parent = {start: None}
    heap = [(h(start), 0.0, start)]
    while heap:
        _, g, cell = heapq.heappop(heap)
        if cell == goal:
            break
        if g > best[cell]:
            continue
        for dy, dx, step_cost in steps:
            neighbour = (cell[0] + dy, cell[1] + dx)
            if not (0 <= neighbour[0] < ny and 0 <= neighbour[1] < nx) or not walk[neighbour]:
                continue
            if dy and dx and not (walk[cell[0] + dy, cell[1]] and walk[cell[0], cell[1] + dx]):
                continue  # no corner cutting
            new_g = g + step_cost
            if new_g < best.get(neighbour, np.inf):
                best[neighbour] = new_g
                parent[neighbour] = cell
                heapq.heappush(heap, (new_g + h(neighbour), new_g, neighbour))
    if goal not in parent:
        raise RuntimeError(f"no walkable path between cells {start} and {goal}")
    out, cell = [], goal
    while cell is not None:
        out.append(cell)
        cell = parent[cell]
    return out[::-1]


def _line_free(walk, p, q, res):
    """Whether the segment p-q stays on walkable cells (tested every half cell)."""
    num_tests = int(np.ceil(np.hypot(*(q - p)) / (res * 0.5))) + 1
    for frac in np.linspace(0, 1, num_tests):
        x = p + frac * (q - p)
        j, i = int(x[1] // res), int(x[0] // res)
        if not (0 <= j < walk.shape[0] and 0 <= i < walk.shape[1]) or not walk[j, i]:
            return False
    return True


def plan_path(walk, p, q, res=world.GRID_RESOLUTION) -> np.ndarray:
    """A smooth walkable polyline [K, 2] from p to q (both exact endpoints)."""
    start = _nearest_walkable(walk, _cell(p, res))
    goal = _nearest_walkable(walk, _cell(q, res))
    cells = _astar(walk, start, goal)
    points = (
        [np.asarray(p, np.float64)]
        + [(np.array([col, row]) + 0.5) * res for row, col in cells]
        + [np.asarray(q, np.float64)]
    )
    # String pulling: keep only the points needed for lines of sight.
    out, i = [points[0]], 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and not _line_free(walk, points[i], points[j], res):
            j -= 1
        out.append(points[j])
        i = j
    path = np.array(out)
    # Chaikin corner cutting rounds the turns; endpoints stay put.
    for _ in range(3):
        if len(path) < 3:
            break
        a, b = path[:-1], path[1:]
        mid = np.stack([0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b], 1).reshape(-1, 2)
        path = np.concatenate([path[:1], mid[1:-1], path[-1:]])
    return path


# ---------------------------------------------------------------------------
# The plan.
# ---------------------------------------------------------------------------


def _smooth(x, sigma_s):
    return ndimage.gaussian_filter1d(x, sigma_s * RATE, mode="nearest")


def plan_take(kitchen: world.Kitchen, steps: list[Step], rng: np.random.Generator) -> Plan:
    """Head motion for a person doing `steps` in order in `kitchen`."""
    dt = 1.0 / RATE
    walk = kitchen.walkable()
    head = float(rng.uniform(1.52, 1.72))
    v_max = float(rng.uniform(0.8, 1.1))
    accel = 1.2
    xs, yaws, pitches, zs = [], [], [], []  # per-sample targets
    segments, stands = [], []
    t_now = 0.0

    def emit(x, yaw, pitch, z):
        xs.append(x)
        yaws.append(yaw)
        pitches.append(pitch)
        zs.append(z)

    # Group consecutive steps at one station into one stand.
    visits = []
    for step in steps:
        if visits and visits[-1][0] == step.station:
            visits[-1][1].append(step)
        else:
            visits.append((step.station, [step]))

    pos = np.asarray(kitchen.start, np.float64)
    yaw = float(np.arctan2(*(kitchen.stations[visits[0][0]].stand - pos)[::-1]))
    # A short still start, then the visits.
    num_start = int(1.5 * RATE)
    for _ in range(num_start):
        emit(pos.copy(), yaw, 0.35, head)
    t_now = num_start * dt

    for station_name, group in visits:
        station = kitchen.stations[station_name]
        facing = station.facing_yaw()
        normal = np.array(furniture.FRONTS[station.front], np.float64)
        lateral = np.array([-normal[1], normal[0]])
        # Where the person stands this visit: near the spot, never exactly on it.
        spot = (
            station.stand + lateral * rng.uniform(-0.04, 0.04) + normal * rng.uniform(-0.03, 0.03)
        )
        # --- the stand to come (drawn first: the walk ends where it starts) ---
        durations = [float(rng.uniform(3.5, 7.0)) for _ in group]
        total = sum(durations) + 0.4
        num_stand = int(total * RATE)
        t_stand = np.arange(num_stand) * dt
        phases = rng.uniform(0, 2 * np.pi, 6)
        wobble = 0.16 * np.sin(2 * np.pi * 0.09 * t_stand + phases[0]) + 0.07 * np.sin(
            2 * np.pi * 0.23 * t_stand + phases[1]
        )
        pitch = (
            _PITCH[station.kind]
            + float(rng.uniform(-0.08, 0.08))
            + 0.07 * np.sin(2 * np.pi * 0.17 * t_stand + phases[2])
        )
        # Sway, plus a slow shuffle along the station's front (about 0.03 m/s at most).
        # Both centred on the spot, so a task's mean position stays within a few cm of it.
        sway = 0.01 * np.sin(2 * np.pi * 0.21 * t_stand + phases[3])
        drift = 0.05 * np.sin(2 * np.pi * 0.06 * t_stand + phases[4])
        sway_x = sway * normal[0] + drift * lateral[0]
        sway_y = sway * normal[1] + drift * lateral[1]
        sway_z = 0.006 * np.sin(2 * np.pi * 0.13 * t_stand + phases[5])
        # --- walk ---
        path = plan_path(walk, pos, spot + np.array([sway_x[0], sway_y[0]]))
        legs = np.diff(path, axis=0)
        leg_lengths = np.hypot(legs[:, 0], legs[:, 1])
        length = float(leg_lengths.sum())
        if length > 0.05:
            cum_length = np.concatenate([[0.0], np.cumsum(leg_lengths)])
            # Trapezoidal speed profile (triangular when the walk is short).
            t_accel = min(v_max / accel, np.sqrt(length / accel))
            v_peak = accel * t_accel
            t_cruise = max(0.0, (length - v_peak * t_accel) / v_peak)
            t_total = 2 * t_accel + t_cruise
            t_walk = np.minimum(np.arange(1, int(np.ceil(t_total * RATE)) + 1) * dt, t_total)
            travelled = np.where(
                t_walk < t_accel,
                0.5 * accel * t_walk**2,
                np.where(
                    t_walk < t_accel + t_cruise,
                    0.5 * v_peak * t_accel + v_peak * (t_walk - t_accel),
                    length - 0.5 * accel * np.maximum(t_total - t_walk, 0) ** 2,
                ),
            )
            speed = np.where(
                t_walk < t_accel,
                accel * t_walk,
                np.where(
                    t_walk < t_accel + t_cruise, v_peak, accel * np.maximum(t_total - t_walk, 0)
                ),
            )
            px = np.interp(travelled, cum_length, path[:, 0])
            py = np.interp(travelled, cum_length, path[:, 1])
            heading = np.arctan2(np.gradient(py), np.gradient(px))
            # Before moving, and in the last stretch, the head turns towards the goal's facing.
            w_end = np.clip((travelled - (length - 0.6)) / 0.6, 0, 1)
            heading = np.unwrap(np.concatenate([[yaw], heading]))[1:]
            target = facing + 2 * np.pi * np.round((heading[-1] - facing) / (2 * np.pi))
            heading = heading * (1 - w_end) + target * w_end
            # Step bob and sideways sway, phase-locked to distance walked.
            phase = 2 * np.pi * travelled / 0.7
            right = np.stack([np.sin(heading), -np.cos(heading)], -1)
            side = 0.012 * np.sin(phase / 2)[:, None] * right * np.clip(speed / 0.5, 0, 1)[:, None]
            bob = 0.015 * np.sin(phase) * np.clip(speed / 0.5, 0, 1)
            for k in range(len(t_walk)):
                emit(np.array([px[k], py[k]]) + side[k], float(heading[k]), 0.3, head + bob[k])
            t_now += len(t_walk) * dt
            pos = np.array([px[-1], py[-1]])
            yaw = float(heading[-1])
        # --- stand ---
        base_yaw = yaw + (facing - yaw + np.pi) % (2 * np.pi) - np.pi
        for k in range(num_stand):
            emit(
                spot + np.array([sway_x[k], sway_y[k]]),
                float(base_yaw + wobble[k] - wobble[0]),
                float(pitch[k]),
                head + sway_z[k],
            )
        t_start = t_now
        stands.append((t_start, t_start + num_stand * dt, station_name, station.stand.copy()))
        t = t_start + 0.2
        for step, duration in zip(group, durations, strict=True):
            segments.append(
                (round(t + SEGMENT_MARGIN, 3), round(t + duration - SEGMENT_MARGIN, 3), step)
            )
            t += duration
        t_now += num_stand * dt
        pos = spot + np.array([sway_x[-1], sway_y[-1]])
        yaw = float(base_yaw + wobble[-1] - wobble[0])

    # A last second standing still.
    for _ in range(int(RATE)):
        emit(pos.copy(), yaw, pitches[-1], zs[-1])

    num_samples = len(xs)
    t = np.arange(num_samples) * dt
    xy = np.array(xs)
    yaw_s = _smooth(np.unwrap(np.array(yaws)), 0.12)
    pitch_s = _smooth(np.array(pitches), 0.25)
    phases = rng.uniform(0, 2 * np.pi, 2)
    roll = 0.03 * np.sin(2 * np.pi * 0.11 * t + phases[0]) + 0.015 * np.sin(
        2 * np.pi * 0.29 * t + phases[1]
    )
    pos3 = np.concatenate([xy, np.array(zs)[:, None]], 1)
    return Plan(t, pos3, yaw_s, pitch_s, roll, segments, stands, head)


def draw_steps(
    activity: str, rng: np.random.Generator, n_range=(6, 12), stations=None
) -> list[Step]:
    """An ordered subset of the activity's recipe, one or two steps done again later on.

    The number of steps (repeats included) is drawn from `n_range` (inclusive;
    a step or two more when the range is tiny and several drawn steps are done twice).
    A drawn two-station keystep (`language.TWO_STATIONS`) is done at both of its
    stations with probability `BOTH_STATIONS_P` (two segments, the second visit
    not right after the first; these second visits take the place of the repeats),
    otherwise once at either station. `stations`: the station kinds the kitchen
    has (None: all); a keystep whose second station is missing is done at its
    first, one whose stations are all missing is left out. A repeat is done at
    the same station as its first time.
    """
    if activity not in language.ACTIVITIES:
        raise ValueError(
            f"unknown activity {activity!r}; choose from {sorted(language.ACTIVITIES)}"
        )
    lo, hi = n_range
    if not 3 <= lo <= hi:
        raise ValueError(f"keystep range must satisfy 3 <= min <= max, got {n_range}")
    _, recipe = language.ACTIVITIES[activity]
    present = set(language.STATION_KINDS if stations is None else stations)
    n_total = int(rng.integers(lo, hi + 1))
    n_rep = 1 if n_total < 8 else int(rng.integers(1, 3))
    # Steps whose stations the kitchen lacks are left out.
    doable = [
        i for i, name in enumerate(recipe) if set(language.KEYSTEP_BY_NAME[name].stations) & present
    ]
    if len(doable) < 2:
        raise ValueError(
            f"activity {activity!r} needs stations the kitchen lacks; it has {sorted(present)}"
        )
    n_unique = min(n_total - n_rep, len(doable))
    seq = [int(i) for i in np.sort(rng.choice(doable, size=n_unique, replace=False))]
    # Where each drawn step is done, in visit order (two stations: done at both).
    where = {}
    for i in seq:
        keystep = language.KEYSTEP_BY_NAME[recipe[i]]
        usable = [s for s in keystep.stations if s in present]
        if len(usable) == 2:
            if rng.random() < 0.5:
                usable = usable[::-1]
            both = rng.random() < BOTH_STATIONS_P
            where[i] = usable if both else usable[:1]
        else:
            where[i] = usable
    # Second visits count as repeats; with more of them than repeats, drop other steps.
    twice = [i for i in seq if len(where[i]) == 2]
    singles = [i for i in seq if len(where[i]) == 1]
    n_drop = min(max(len(twice) - n_rep, 0), max(len(seq) - 3, 0), len(singles))
    for i in rng.choice(singles, size=n_drop, replace=False) if n_drop else ():
        seq.remove(int(i))
    n_rep = max(n_rep - len(twice), 0)
    # (recipe index, station) in order.
    out = [(i, where[i][0]) for i in seq]
    for _ in range(n_rep):
        # Repeat a step later on (stir again, wash hands again), never right after itself.
        counts = collections.Counter(i for i, _ in out)
        choices = [
            j for j in range(len(out) - 1) if counts[out[j][0]] == 1 and len(where[out[j][0]]) == 1
        ]
        if not choices:
            break
        j = choices[int(rng.integers(len(choices)))]
        out.insert(int(rng.integers(j + 2, len(out) + 1)), out[j])
    for i in twice:
        # The other station's visit, anywhere but right before or after the first.
        j = next(k for k, (step, _) in enumerate(out) if step == i)
        slots = [p for p in range(len(out) + 1) if p not in (j, j + 1)]
        out.insert(slots[int(rng.integers(len(slots)))], (i, where[i][1]))
    steps = []
    for i, station in out:
        steps.append(Step(language.KEYSTEP_BY_NAME[recipe[i]], station, i + 1))
    return steps


def visits_by_keystep(steps: list[Step]) -> dict[int, list[str]]:
    """{step_unique_id: [the distinct stations it is done at, in order of first visit]}."""
    out: dict[int, list[str]] = {}
    for step in steps:
        stations = out.setdefault(step.keystep.unique_id, [])
        if step.station not in stations:
            stations.append(step.station)
    return out
