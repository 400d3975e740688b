"""Wall-clock timing shared by the benchmarks."""

from __future__ import annotations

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
