"""A small generated Ego-Exo4D dataset with known ground truth, for the reader tests.

`build(root)` writes two takes of one capture in the real layout (through
`data_pipeline.egoexo_writer.write_dataset`) and returns their `TruthTake`s.
The ground truth is defined directly on the *RGB camera*: a head that stands
at stations (small sway, head pitched down 30-40 degrees and rolling +-8
degrees, yaw swinging +-0.3 rad) and walks between them at about 1 m/s. The
device pose written to the trajectory is `T_world_rgb @ inv(T_DEVICE_RGB)`,
with a known non-identity T_DEVICE_RGB, so a reader that ignores the
calibration sees positions ~7 cm off and yaws ~10 degrees off.

Traps for a careless reader:
  * the device clock starts at ~8000 s, and take 1's frame times have jitter
    and a 0.5 s gap (a recording hiccup), so frame time != first time + i/fps;
  * the takes share a capture: take 2's timesync rows follow take 1's;
  * the ego camera is "aria02", listed after an exo camera;
  * the videos are at 10 and 8 fps, not 30;
  * take 2's online calibration is in the older stringified format;
  * task 101 is done twice in take 1 (two segments, two spots), tasks 102 and
    105 overlap, 106 happens while walking (dropped), 103 runs past the video's
    end and 107 lies wholly after it (dropped).

Phase boundaries sit halfway between frames, so whether a frame is still is
never ambiguous. `expected(truth, stride, min_still)` applies prepare's
documented rules to the truth, independently of its code.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from data_pipeline import egoexo_layout as layout
from data_pipeline import egoexo_writer as writer
from data_pipeline import prepare
from slapjax import regions

HEAD_HEIGHT = 1.55
TRAJ_RATE_HZ = 200.0
CLOCK_START_S = 8000.123456
STAND_SPEED_LIMIT = 0.1


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# Upright camera axes (x right, y down, z forward) -> world, for a camera
# looking along world +x with a level head.
R_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# The RGB camera in the device frame: the upright camera tilted 12 degrees
# down and 9 degrees sideways, 7 cm from the device origin.
T_DEVICE_RGB = np.eye(4)
T_DEVICE_RGB[:3, :3] = layout.R_RAW_UPRIGHT @ _rx(np.radians(-12.0)) @ _ry(np.radians(9.0))
T_DEVICE_RGB[:3, 3] = [0.03, -0.06, 0.012]


def rgb_rotation(yaw, down, roll) -> np.ndarray:
    """World rotation of the upright RGB camera: heading `yaw`, pitched `down`, rolled."""
    return _rz(yaw) @ _ry(down) @ _rx(roll) @ R_BASE


@dataclasses.dataclass
class Phase:
    kind: str  # "stand" or "walk"
    frames: int
    spot: tuple[float, float] = (0.0, 0.0)  # stand: where
    facing: float = 0.0  # stand: base yaw


@dataclasses.dataclass
class TruthTake:
    spec: writer.TakeSpec
    phases: list[Phase]
    bounds: np.ndarray  # device-time (s) phase boundaries [len(phases) + 1]
    frame_time_s: np.ndarray  # device time of each video frame

    def phase_at(self, t: float) -> int:
        return int(np.searchsorted(self.bounds, t, side="right") - 1)

    def rgb_pose(self, t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """(position [3], yaw, R_world_rgb [3, 3]) of the RGB camera at device time t."""
        k = self.phase_at(t)
        ph = self.phases[k]
        if ph.kind == "stand":
            pos, yaw = self._stand(k, t)
            return pos, yaw, self._stand_rotation(k, t)
        a = self._stand(k - 1, self.bounds[k])[0]
        b = self._stand(k + 1, self.bounds[k + 1])[0]
        u = (t - self.bounds[k]) / (self.bounds[k + 1] - self.bounds[k])
        heading = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
        return a + u * (b - a), heading, rgb_rotation(heading, np.radians(10.0), 0.0)

    def _stand(self, k: int, t: float):
        ph = self.phases[k]
        s = t - self.bounds[k] if np.isfinite(self.bounds[k]) else t - self.frame_time_s[0]
        pos = np.array([
            ph.spot[0] + 0.008 * np.sin(2 * np.pi * 0.4 * s),
            ph.spot[1] + 0.008 * np.sin(2 * np.pi * 0.3 * s + 1.0),
            HEAD_HEIGHT + 0.005 * np.sin(2 * np.pi * 0.5 * s),
        ])  # fmt: skip
        yaw = ph.facing + 0.3 * np.sin(2 * np.pi * 0.25 * s + 0.5)
        return pos, float(yaw)

    def _stand_rotation(self, k: int, t: float):
        s = t - self.bounds[k] if np.isfinite(self.bounds[k]) else t - self.frame_time_s[0]
        _, yaw = self._stand(k, t)
        down = np.radians(35.0 + 5.0 * np.sin(2 * np.pi * 0.2 * s))
        roll = np.radians(8.0 * np.sin(2 * np.pi * 0.3 * s + 0.3))
        return rgb_rotation(yaw, down, roll)

    def device_pose(self, t: float) -> np.ndarray:
        p, _, R = self.rgb_pose(t)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T @ np.linalg.inv(T_DEVICE_RGB)

    def device_velocity(self, t: float, h: float = 5e-4) -> np.ndarray:
        """Device-frame linear velocity (central difference of the device origin)."""
        T = self.device_pose(t)
        v_world = (self.device_pose(t + h)[:3, 3] - self.device_pose(t - h)[:3, 3]) / (2 * h)
        return T[:3, :3].T @ v_world

    def still(self, i: int) -> bool:
        return self.phases[self.phase_at(self.frame_time_s[i])].kind == "stand"


def _make_take(name, uid, fps, phases, segments, t0, *, gap_after=None, **spec_kw) -> TruthTake:
    n = sum(p.frames for p in phases)
    i = np.arange(n)
    jitter = 0.004 * np.sin(1.7 * i)  # +-4 ms
    t = t0 + i / fps + jitter
    if gap_after is not None:
        t[gap_after + 1 :] += 0.5
    ends = np.cumsum([p.frames for p in phases])[:-1]
    bounds = np.concatenate([[-np.inf], (t[ends - 1] + t[ends]) / 2, [np.inf]])
    truth = TruthTake(None, phases, bounds, t)

    traj_t = np.arange(t[0] - 0.3, t[-1] + 0.3, 1.0 / TRAJ_RATE_HZ)
    traj_us = np.rint(traj_t * 1e6).astype(np.int64)
    T = np.stack([truth.device_pose(x * 1e-6) for x in traj_us])
    v = np.stack([truth.device_velocity(x * 1e-6) for x in traj_us])
    frames = np.zeros((n, 32, 32, 3), np.uint8)
    for k in range(n):  # a colour per phase, a bar moving with the frame index
        frames[k] = (40 * truth.phase_at(t[k]) + 30) % 255
        frames[k, :, k % 32] = 255
    truth.spec = writer.TakeSpec(
        take_name=name,
        take_uid=uid,
        university_name="fixtureuni",
        physical_setting_uid=7,
        task_name="Cooking Noodles",
        frames=frames,
        fps=fps,
        frame_device_time_ns=np.rint(t * 1e9).astype(np.int64),
        traj_time_us=traj_us,
        T_world_device=T,
        velocity_device=v,
        segments=[writer.Segment(*s) for s in segments],
        T_device_rgb=T_DEVICE_RGB,
        aria_id="aria02",
        **spec_kw,
    )
    return truth


def _stand(frames, spot, facing):
    return Phase("stand", frames, spot, facing)


def _walk(frames):
    return Phase("walk", frames)


STOVE, SINK, COUNTER, FRIDGE, TABLE = (2.0, 1.0), (0.0, 2.5), (3.0, 3.2), (-1.0, 0.0), (1.0, 4.0)

# (start_time, end_time, step_unique_id, step_id, step_name, step_description)
TAKE1_SEGMENTS = [
    (0.25, 2.85, 101, 1, "Boil water", "fill the pot and put it on the stove"),
    (4.35, 6.75, 102, 2, "Rinse the vegetables", "rinse the vegetables in the sink"),
    (6.15, 7.35, 105, 5, "Wash hands", "wash your hands"),
    (8.45, 10.95, 101, 1, "Boil water", "check the water is boiling"),
    (11.05, 12.05, 106, 6, "Fetch a plate", "get a plate"),
    (12.35, 17.0, 103, 3, "Chop the onions", "Chop the onions"),
    (15.5, 16.5, 107, 7, "Serve", "serve the noodles"),
]
TAKE2_SEGMENTS = [
    (0.2, 2.3, 201, 8, "Take out the eggs", "take the eggs from the fridge"),
    (4.1, 7.3, 101, 1, "Boil water", "boil some water"),
    (8.6, 10.9, 203, 9, "Set the table", "lay the table"),
]
REPHRASINGS = {"Boil water": ["bring water to a boil", "Boil some water"]}


def phase_spans(phases) -> list[tuple[int, int]]:
    """[first, last] frame index of each (kind, frames, spot) phase of a take."""
    ends = np.cumsum([p[1] for p in phases])
    return [(int(e - p[1]), int(e - 1)) for e, p in zip(ends, phases, strict=True)]


def phase_segment(phases, phase: int, fps: float) -> tuple[float, float]:
    """A keystep segment (s) around one phase, clipped to the video as prepare clips it."""
    first, last = phase_spans(phases)[phase]
    return max(0.0, first / fps - 0.05), last / fps + 0.05


def truths() -> list[TruthTake]:
    """The two takes' truth, without writing anything (tests/conftest.py writes them once)."""
    take1 = _make_take(
        "fixt_k1_1",
        "00000000-0000-4000-8000-000000000001",
        10.0,
        [
            _stand(30, STOVE, 0.2),
            _walk(15),
            _stand(25, SINK, 1.9),
            _walk(15),
            _stand(25, (STOVE[0] + 0.3, STOVE[1] - 0.2), -0.1),
            _walk(12),
            _stand(28, COUNTER, 2.8),
        ],
        TAKE1_SEGMENTS,
        CLOCK_START_S,
        gap_after=60,
    )
    t0 = take1.frame_time_s[-1] + 20.0
    take2 = _make_take(
        "fixt_k1_2",
        "00000000-0000-4000-8000-000000000002",
        8.0,
        [
            _stand(20, FRIDGE, -2.5),
            _walk(12),
            _stand(28, (STOVE[0] - 0.2, STOVE[1] + 0.1), 0.4),
            _walk(8),
            _stand(12, TABLE, 1.2),
        ],
        TAKE2_SEGMENTS,
        t0,
        split="val",
        calibration_format="stringified",
    )
    takes = [take1, take2]
    for truth in takes:  # the generator's own promise: still means slow
        for i, t in enumerate(truth.frame_time_s):
            speed = np.linalg.norm(truth.device_velocity(t))
            assert (speed < STAND_SPEED_LIMIT) == truth.still(i), (truth.spec.take_name, i, speed)
    return takes


def build(root) -> list[TruthTake]:
    """Writes the dataset under `root`; returns the two takes' truth."""
    takes = truths()
    writer.write_dataset(root, [t.spec for t in takes], rephrasings=REPHRASINGS)
    return takes


def run_prepare(root, out, capsys, *extra) -> tuple[int, str, str]:
    """`prepare` from `root` to `out` (stills of 5 frames, then `extra` flags), as the command
    runs it: (exit status, what it printed, its stderr), read from pytest's `capsys`."""
    argv = ["--root", str(root), "--out", str(out), "--min-still-frames", "5", *extra]
    rc = prepare.main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@dataclasses.dataclass
class Expected:
    kept: list[int]  # kept video frame indices
    position: dict[int, np.ndarray]  # per kept frame
    yaw: dict[int, float]
    task_of_frame: dict[int, str | None]
    tasks: dict[str, regions.Region]  # kept tasks
    dropped: set[str]
    segments: dict[str, list[list[float]]]


def expected(truth: TruthTake, stride: int, min_still: int) -> Expected:
    spec = truth.spec
    n, fps = len(spec.frames), spec.fps
    duration = n / fps
    still = np.array([truth.still(i) for i in range(n)])
    kept = [i for i in range(n) if still[i] and i % stride == 0]
    by_id: dict[str, list] = {}
    for s in sorted(spec.segments, key=lambda s: s.start_time):
        by_id.setdefault(str(s.step_unique_id), []).append(s)
    tasks, dropped, segs_out = {}, set(), {}
    for tid, segs in by_id.items():
        clipped = [
            [s.start_time, min(s.end_time, duration)]
            for s in segs
            if s.start_time <= min(s.end_time, duration)
        ]
        frames = [i for i in range(n) if still[i] and any(a <= i / fps <= b for a, b in clipped)]
        if len(frames) < min_still:
            dropped.add(tid)
            continue
        tasks[tid] = regions.fit_region(
            np.stack([truth.rgb_pose(truth.frame_time_s[i])[0] for i in frames])
        )
        segs_out[tid] = clipped
    spans = sorted((a, b, tid) for tid, segs in segs_out.items() for a, b in segs)
    task_of_frame = {i: next((tid for a, b, tid in spans if a <= i / fps <= b), None) for i in kept}
    return Expected(
        kept=kept,
        position={i: truth.rgb_pose(truth.frame_time_s[i])[0] for i in kept},
        yaw={i: truth.rgb_pose(truth.frame_time_s[i])[1] for i in kept},
        task_of_frame=task_of_frame,
        tasks=tasks,
        dropped=dropped,
        segments=segs_out,
    )


def check_scene(scene: dict, exp: Expected, *, tol_m: float = 0.01, tol_yaw: float = 3e-3):
    """Asserts that a scene.json dict matches the truth (AssertionError otherwise)."""
    got_kept = [f["index"] for f in scene["frames"]]
    assert got_kept == exp.kept, f"kept frames {got_kept} != {exp.kept}"
    for f in scene["frames"]:
        i = f["index"]
        err = np.linalg.norm(np.array(f["position"]) - exp.position[i])
        assert err < tol_m, f"frame {i}: position off by {err:.4f} m"
        dyaw = abs((f["yaw"] - exp.yaw[i] + np.pi) % (2 * np.pi) - np.pi)
        assert dyaw < tol_yaw, f"frame {i}: yaw off by {dyaw:.4f} rad"
        assert f["task"] == exp.task_of_frame[i], f"frame {i}: task {f['task']}"
    got = {t["id"]: t for t in scene["tasks"]}
    assert set(got) == set(exp.tasks), f"tasks {sorted(got)} != {sorted(exp.tasks)}"
    assert {d["id"] for d in scene["dropped_tasks"]} == exp.dropped
    for tid, region in exp.tasks.items():
        err = np.linalg.norm(np.array(got[tid]["mean"]) - region.mean)
        assert err < tol_m, f"task {tid}: mean off by {err:.4f} m"
        assert abs(got[tid]["sigma"] - region.sigma) < tol_m, f"task {tid}: sigma"
        np.testing.assert_allclose(got[tid]["segments"], exp.segments[tid], atol=1e-6)
