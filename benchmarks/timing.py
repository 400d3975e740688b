"""Wall-clock timing shared by the benchmarks."""

from __future__ import annotations

import pathlib
import statistics
import time


def wall_times(fn, repeats: int) -> list[float]:
    """Seconds of each of `repeats` calls of `fn` (block on async results inside `fn`)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def median_time(fn, repeats: int) -> float:
    return statistics.median(wall_times(fn, repeats))


def interleaved(fns: dict, repeats: int) -> tuple[dict, dict]:
    """(wall seconds, process CPU seconds) of every call of each zero-argument callable over
    `repeats` rounds, timed round-robin so that slow drifts in load hit all alike."""
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - start)
            cpu[k].append(time.process_time() - start_cpu)
    return wall, cpu


def loadavg() -> list[str]:
    """The 1, 5 and 15 minute load averages as /proc/loadavg writes them (["unknown"] where
    there is none)."""
    try:
        return pathlib.Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        return ["unknown"]
