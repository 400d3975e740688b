"""Takes per minute of `python -m data_pipeline prepare` against `--jobs`, on generated takes.

    .venv/bin/python -m benchmarks.prepare_scale [--small] [--takes 12] [--seconds 30]
        [--fps 30] [--size 448] [--jobs 1 2 CORES] [--repeats 1] [--out runs/benchmarks]

Generates `--takes` takes in the Ego-Exo4D layout (`data_pipeline.egoexo_writer`), each
`--seconds` of `--size` px H.264 video at `--fps` (one video, written once and copied into
every take: the takes differ in name, capture and trajectory, so each costs the same), a
wearer who stands at five stations for 4 s and walks 1.5 s between them, and one keystep
per station. Then runs the command with each `--jobs` value as a fresh process (interpreter
and imports included, as a user runs it), `--repeats` times round-robin, keeps the fastest
run of each, checks that every run wrote the same bytes, and prints takes per minute and
each setting's ratio to `--jobs 1`, all measured in this run. The command's fixed start-up
(a run that selects no take) is timed apart. `--small` is a quick run (4 takes of 8 s at
224 px). Writes prepare_scale.json and prepare_scale.md under `--out`.
"""

from __future__ import annotations

import argparse
import fractions
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import av
import numpy as np

from benchmarks import common
from data_pipeline import egoexo_layout as layout
from data_pipeline import egoexo_writer as writer

REPO = pathlib.Path(__file__).resolve().parents[1]
STATIONS = 5
STAND_S, WALK_S = 4.0, 1.5
TRAJ_RATE_HZ = 100.0
HEAD_HEIGHT = 1.55


# ----------------------------------------------------------------------------
# Generated takes.
# ----------------------------------------------------------------------------


def _station(k: int) -> np.ndarray:
    a = 2 * np.pi * (k % STATIONS) / STATIONS
    return np.array([1.5 * np.cos(a), 1.5 * np.sin(a), HEAD_HEIGHT])


def _motion(t: np.ndarray, phase_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(position [M, 3], heading [M]) at seconds `t` from the first frame."""
    cycle = STAND_S + WALK_S
    u = (t + phase_s) / cycle
    k = np.floor(u).astype(int)
    walking = (u - k) * cycle > STAND_S
    s = np.clip(((u - k) * cycle - STAND_S) / WALK_S, 0.0, 1.0)
    a = np.stack([_station(i) for i in k])
    b = np.stack([_station(i + 1) for i in k])
    position = a + np.where(walking, s, 0.0)[:, None] * (b - a)
    step = b - a
    heading = np.where(walking, np.arctan2(step[:, 1], step[:, 0]), np.arctan2(a[:, 1], a[:, 0]))
    return position, heading


def _device_rotation(heading: float) -> np.ndarray:
    """R_world_device of a level head facing `heading`: device x down, y left, z forward."""
    z = np.array([np.cos(heading), np.sin(heading), 0.0])
    x = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def take_spec(index: int, *, seconds: float, fps: float) -> writer.TakeSpec:
    """Take `index`: its own capture, clock and start along the stations (no frames yet)."""
    n = int(round(seconds * fps))
    phase_s = 0.7 * index  # each take starts somewhere else in the cycle
    t0_s = 1000.0 + 97.0 * index
    t = np.arange(n) / fps
    traj_t = np.arange(-0.3, n / fps + 0.3, 1.0 / TRAJ_RATE_HZ)
    position, heading = _motion(traj_t, phase_s)
    T = np.tile(np.eye(4), (len(traj_t), 1, 1))
    T[:, :3, :3] = np.stack([_device_rotation(h) for h in heading])
    T[:, :3, 3] = position
    v_world = np.gradient(position, traj_t, axis=0)
    velocity = np.einsum("mji,mj->mi", T[:, :3, :3], v_world)  # R^T v
    segments, k = [], 0
    cycle = STAND_S + WALK_S
    while k * cycle - phase_s < seconds:
        start = max(0.0, k * cycle - phase_s)
        end = min(seconds, k * cycle - phase_s + STAND_S)
        if end > start:
            station = k % STATIONS
            segments.append(
                writer.Segment(
                    start, end, 100 + station, station, f"Task {station}", f"do task {station}"
                )
            )
        k += 1
    return writer.TakeSpec(
        take_name=f"scale_c{index:03d}_1",
        take_uid=f"00000000-0000-4000-8000-{index:012d}",
        university_name="bench",
        physical_setting_uid=index % 3,
        task_name="Cooking",
        frames=np.zeros((n, 16, 16, 3), np.uint8),  # placeholders; the real video is copied in
        fps=fps,
        frame_device_time_ns=np.rint((t0_s + t) * 1e9).astype(np.int64),
        traj_time_us=np.rint((t0_s + traj_t) * 1e6).astype(np.int64),
        T_world_device=T,
        velocity_device=velocity,
        segments=segments,
        T_device_rgb=layout.upright_rgb_in_device(),
    )


def write_video(path: pathlib.Path, *, frames: int, size: int, fps: float) -> None:
    """H.264 frames with texture and motion, so that decoding costs what real video does."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:size, 0:size]
    base = np.stack([x * 255 // size, y * 255 // size, (x + y) * 127 // size], -1)
    textures = [
        np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8) for _ in range(8)
    ]
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fractions.Fraction(fps).limit_denominator())
        stream.height = stream.width = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "preset": "veryfast"}
        for i in range(frames):
            image = np.roll(textures[i % len(textures)], 3 * i, axis=1)
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def generate(
    root: pathlib.Path, *, takes: int, seconds: float, fps: float, size: int
) -> tuple[int, float]:
    """Writes the takes under `root`; returns (frames per take, the video's Mbit/s)."""
    specs = [take_spec(i, seconds=seconds, fps=fps) for i in range(takes)]
    writer.write_dataset(root, specs)
    n = len(specs[0].frames)
    video = root / "video.mp4"
    write_video(video, frames=n, size=size, fps=fps)
    mbps = video.stat().st_size * 8e-6 / seconds
    for spec in specs:
        [path] = (root / "takes" / spec.take_name / "frame_aligned_videos").glob("*.mp4")
        shutil.copyfile(video, path)
    video.unlink()
    return n, mbps


# ----------------------------------------------------------------------------
# Timing.
# ----------------------------------------------------------------------------


def run_prepare(root, out, *extra) -> tuple[float, float, str]:
    """(wall seconds, CPU seconds, stdout) of one `prepare` command in a fresh process.

    The CPU time is the command's own (all its threads), not its pool's: the workers are
    children of the pool's server process, which is never waited for.
    """
    command = [sys.executable, "-m", "data_pipeline", "prepare", "--root", str(root)]
    with tempfile.TemporaryFile("w+") as stdout, tempfile.TemporaryFile("w+") as stderr:
        with common.timer() as t:
            proc = subprocess.Popen(
                [*command, "--out", str(out), *extra], cwd=REPO, stdout=stdout, stderr=stderr
            )
            _, status, usage = os.wait4(proc.pid, 0)
        seconds = t.s
        proc.returncode = os.waitstatus_to_exitcode(status)
        stdout.seek(0)
        stderr.seek(0)
        if proc.returncode != 0 and "--takes" not in extra:
            raise RuntimeError(f"prepare failed ({proc.returncode}):\n{stderr.read()[-2000:]}")
        return seconds, usage.ru_utime + usage.ru_stime, stdout.read()


def sha256s(folder: pathlib.Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def measure(root, tmp, *, takes: int, jobs: list[int], repeats: int) -> dict:
    startup, _, _ = run_prepare(root, tmp / "none", "--takes", "no_such_take")
    times: dict[int, list[float]] = {j: [] for j in jobs}
    cpu: dict[int, list[float]] = {j: [] for j in jobs}
    reference, identical, kept = None, True, 0
    for _ in range(repeats):
        for j in jobs:
            out = tmp / f"out_jobs{j}"
            shutil.rmtree(out, ignore_errors=True)
            seconds, cpu_s, stdout = run_prepare(root, out, "--jobs", str(j))
            if not stdout.startswith(f"prepared {takes} of {takes} selected takes"):
                raise RuntimeError(f"unexpected summary: {stdout!r}")
            times[j].append(seconds)
            cpu[j].append(cpu_s)
            files = sha256s(out)
            kept = sum(1 for name in files if name.endswith(".jpg"))
            reference = reference or files
            identical &= files == reference
    best = {j: min(t) for j, t in times.items()}
    fastest = {j: t.index(best[j]) for j, t in times.items()}
    rows = [
        {
            "jobs": j,
            "wall_s": times[j],
            "best_s": best[j],
            "command_cpu_s": cpu[j][fastest[j]],
            "takes_per_min": 60.0 * takes / best[j],
            "ratio_to_jobs1": best[jobs[0]] / best[j],
        }
        for j in jobs
    ]
    return {"startup_s": startup, "rows": rows, "identical": identical, "kept_frames": kept}


def markdown(result: dict) -> str:
    s = result["setup"]
    serial = result["rows"][0]
    busy = serial["command_cpu_s"] / serial["best_s"]
    lines = [
        "# prepare --jobs: takes per minute",
        "",
        f"{s['takes']} generated takes of {s['seconds']:g} s at {s['fps']:g} fps, "
        f"{s['size']} px H.264 at {s['video_mbps']:.1f} Mbit/s ({s['frames_per_take']} frames "
        f"each, {result['kept_frames']} "
        f"frames kept in all); {result['machine']['cores']} cores, load average "
        f"{result['loadavg'][0]} before, {result['loadavg'][1]} after. Each run is the whole "
        f"command in a fresh process; fastest of {s['repeats']}.",
        "",
        f"| jobs | wall s | takes/min | x jobs={result['rows'][0]['jobs']} |",
        "|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['jobs']} | {r['best_s']:.1f} | {r['takes_per_min']:.1f} | "
            f"{r['ratio_to_jobs1']:.2f}x |"
        )
    lines += [
        "",
        f"Command start-up (interpreter, imports, takes.json, no take): "
        f"{result['startup_s']:.1f} s. Same bytes from every run: "
        f"{'yes' if result['identical'] else 'NO'}. The serial run keeps {busy:.2f} cores "
        "busy on average (its CPU time / wall time: PyAV decodes each video with threads; "
        "below 1 when other load shares the cores).",
    ]
    return "\n".join(lines) + "\n"


def run(
    *,
    small: bool = False,
    takes: int | None = None,
    seconds: float | None = None,
    fps: float = 30.0,
    size: int | None = None,
    jobs=None,
    repeats: int = 1,
) -> dict:
    """Generates the takes and times `prepare` at each `jobs` (default 1, 2 and the cores)."""
    takes = takes or (4 if small else 12)
    seconds = seconds or (8.0 if small else 30.0)
    size = size or (224 if small else 448)
    jobs = sorted(set(jobs or [1, 2, common.cores()]))
    with tempfile.TemporaryDirectory(prefix="prepare-scale-") as tmp:
        tmp = pathlib.Path(tmp)
        with common.timer() as t:
            frames, mbps = generate(tmp / "root", takes=takes, seconds=seconds, fps=fps, size=size)
        print(f"generated {takes} takes of {frames} frames in {t.s:.1f}s")
        before = common.loadavg()[0]
        result = measure(tmp / "root", tmp, takes=takes, jobs=jobs, repeats=repeats)
        after = common.loadavg()[0]
    return {
        "setup": {
            "takes": takes,
            "seconds": seconds,
            "fps": fps,
            "size": size,
            "frames_per_take": frames,
            "video_mbps": round(mbps, 2),
            "jobs": jobs,
            "repeats": repeats,
        },
        "machine": common.machine(),
        "loadavg": [before, after],
        **result,
    }


def figures(result: dict) -> dict:
    return {f"jobs={r['jobs']} / jobs={result['rows'][0]['jobs']}": r["ratio_to_jobs1"]
            for r in result["rows"]}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="4 takes of 8 s at 224 px")
    parser.add_argument("--takes", type=int, default=None, help="default 12 (--small: 4)")
    parser.add_argument("--seconds", type=float, default=None, help="default 30 (--small: 8)")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--size", type=int, default=None, help="default 448 (--small: 224)")
    parser.add_argument("--jobs", type=int, nargs="+", default=None, help="default 1 2 CORES")
    parser.add_argument("--repeats", type=int, default=1)
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    result = run(
        small=args.small, takes=args.takes, seconds=args.seconds, fps=args.fps, size=args.size,
        jobs=args.jobs, repeats=args.repeats,
    )  # fmt: skip
    table = markdown(result)
    print(table, end="")
    common.finish(args, "prepare_scale", result, table)
    return 0 if result["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
