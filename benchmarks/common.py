"""What every benchmark shares: timing, the machine record, reports, figures across processes.

Timing. On a shared CPU, interference only ever adds time, in bursts, so a figure is the
fastest of its repeats (`fastest`, `interleaved`), each callable warmed up first (compiles,
thread pools, first-touch allocations), and callables compared with each other are timed
round-robin so that a slow drift in load hits them alike.

Across processes. The same program can settle into different speeds in different processes
(BENCHMARKS.md: the ViT-B/32 step runs at one of two speeds per process), so one process's
ratio is one draw. `over_processes` runs a benchmark in several fresh interpreters and
`spread` gives each figure as {min, median, max} over them.

Reports. `write_report` writes `<name>.json` (the result with the machine record) and
`<name>.md` atomically (`slapjax.files`), so an interrupted run leaves the previous report.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.metadata
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator

from slapjax import files

REPO = pathlib.Path(__file__).resolve().parents[1]


# =============================================================================
# Timing
# =============================================================================


@dataclasses.dataclass
class Elapsed:
    """Wall and process-CPU seconds of a `timer()` block (set when the block ends)."""

    s: float = 0.0
    cpu_s: float = 0.0


@contextlib.contextmanager
def timer() -> Iterator[Elapsed]:
    """`with timer() as t: ...`, then `t.s` (wall seconds) and `t.cpu_s` (this process's
    CPU seconds, all threads): for one-off spans such as a compile or a data build."""
    out = Elapsed()
    start, start_cpu = time.perf_counter(), time.process_time()
    try:
        yield out
    finally:
        out.s = time.perf_counter() - start
        out.cpu_s = time.process_time() - start_cpu


def interleaved(fns: dict, repeats: int, warmup: int = 0) -> tuple[dict, dict]:
    """(wall seconds, process CPU seconds) of every call of each zero-argument callable over
    `repeats` rounds, timed round-robin after `warmup` untimed rounds. Callables must block
    until their work is done (`jax.block_until_ready`)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            with timer() as t:
                fn()
            wall[k].append(t.s)
            cpu[k].append(t.cpu_s)
    return wall, cpu


def wall_times(fn: Callable, repeats: int, warmup: int = 0) -> list[float]:
    """Seconds of each of `repeats` calls of `fn`, after `warmup` untimed calls."""
    return interleaved({"fn": fn}, repeats, warmup)[0]["fn"]


def fastest(fns: dict, repeats: int, warmup: int = 0) -> dict:
    """{name: fastest wall seconds} of `interleaved`."""
    return {k: min(v) for k, v in interleaved(fns, repeats, warmup)[0].items()}


def fastest_time(fn: Callable, repeats: int, warmup: int = 0) -> float:
    return min(wall_times(fn, repeats, warmup))


def median_time(fn: Callable, repeats: int, warmup: int = 0) -> float:
    return statistics.median(wall_times(fn, repeats, warmup))


# =============================================================================
# The machine record
# =============================================================================


def loadavg() -> list[str]:
    """The 1, 5 and 15 minute load averages as /proc/loadavg writes them (["unknown"] where
    there is none)."""
    try:
        return pathlib.Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        return ["unknown"]


def cores() -> int:
    """CPU cores this process may run on (fewer than os.cpu_count() under a CPU mask)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine() -> dict:
    """Where a figure was measured: CPU, cores, versions, XLA flags, devices, load average.

    JAX's devices are listed only when JAX is already imported (the record must not start a
    backend in a process that has none, such as the parent of `over_processes`)."""
    record = {
        "cpu": cpu_model(),
        "cores": cores(),
        "python": platform.python_version(),
        **{p: _version(p) for p in ("numpy", "jax", "jaxlib", "torch")},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "loadavg": loadavg(),
    }
    if "jax" in sys.modules:
        jax = sys.modules["jax"]
        record["devices"] = f"{jax.device_count()} x {jax.devices()[0].device_kind}"
    return record


def machine_line(m: dict) -> str:
    """One markdown line for a `machine()` record."""
    devices = f"; JAX devices {m['devices']}" if m.get("devices") else ""
    return (
        f"{m['cpu']}, {m['cores']} cores{devices}; python {m['python']}, jax {m['jax']}, "
        f"torch {m['torch']}; XLA_FLAGS `{m['xla_flags'] or '(none)'}`; load average "
        f"{' '.join(m['loadavg'])}"
    )


# =============================================================================
# Reports
# =============================================================================


def write_report(out_dir, name: str, result: dict, markdown: str | None = None) -> list:
    """`out_dir/<name>.json` (with `machine()` when the result has none) and, given the text,
    `out_dir/<name>.md`, each written atomically. Returns the paths."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = result if "machine" in result else {**result, "machine": machine()}
    paths = [out / f"{name}.json"]
    files.atomic_write_text(paths[0], json.dumps(result, indent=2, default=_json_default) + "\n")
    if markdown is not None:
        paths.append(out / f"{name}.md")
        files.atomic_write_text(paths[1], markdown.rstrip() + "\n")
    return paths


def code_block(lines) -> str:
    """The report lines as one markdown code block (what a text report reads as in a .md)."""
    return "\n".join(["```", *lines, "```"]) + "\n"


def _json_default(x):
    # numpy scalars and arrays, tuples of them: what benchmark results hold.
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


# =============================================================================
# Across processes
# =============================================================================


def spread(values) -> dict:
    """{min, median, max, n} of a figure measured once per process."""
    values = [float(v) for v in values]
    return {
        "min": min(values),
        "median": statistics.median(values),
        "max": max(values),
        "n": len(values),
    }


def spreads(per_process: list[dict]) -> dict:
    """{figure: spread} over processes, for every figure that all of them measured."""
    names = [k for k in per_process[0] if all(k in p for p in per_process)]
    return {k: spread([p[k] for p in per_process]) for k in names}


def fmt_spread(s: dict, fmt: Callable[[float], str] = "{:.3g}".format) -> str:
    """'median (min-max, n processes)', or the one value when n = 1."""
    if s["n"] == 1:
        return fmt(s["median"])
    return f"{fmt(s['median'])} ({fmt(s['min'])}-{fmt(s['max'])}, {s['n']} processes)"


def over_processes(
    argv: list[str],
    processes: int,
    *,
    env: dict | None = None,
    timeout: float = 3600,
) -> list[dict]:
    """Runs `python -m <argv...> --json-out FILE` in `processes` fresh interpreters, one after
    another (two at once would share the cores), and returns each one's JSON result.

    The command must write its result to the file `--json-out` names."""
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(processes):
            path = pathlib.Path(tmp) / f"{i}.json"
            cmd = [sys.executable, "-m", *argv, "--json-out", str(path)]
            proc = subprocess.run(
                cmd,
                cwd=REPO,
                env={**os.environ, **(env or {})},
                capture_output=True,
                text=True,
                timeout=timeout,
            )
            if proc.returncode or not path.exists():
                raise RuntimeError(
                    f"{' '.join(argv)} (process {i + 1} of {processes}) failed with exit status "
                    f"{proc.returncode}:\n{proc.stderr[-3000:]}"
                )
            results.append(json.loads(path.read_text()))
    return results


# =============================================================================
# Command lines
# =============================================================================


def add_output_args(parser, out: str | None = "runs/benchmarks") -> None:
    """`--out` (folder of the report; none when `out` is None and it is not given) and
    `--json-out` (the result alone, for `over_processes`)."""
    parser.add_argument("--out", default=out, help="folder for the .json and .md report")
    parser.add_argument("--json-out", default=None, help=argparse.SUPPRESS)


def finish(args, name: str, result: dict, markdown: str | None = None) -> dict:
    """Writes what `add_output_args`' arguments ask for; returns the result with its machine."""
    result = result if "machine" in result else {**result, "machine": machine()}
    if args.out:
        paths = write_report(args.out, name, result, markdown)
        print(f"wrote {', '.join(str(p) for p in paths)}")
    if args.json_out:
        files.atomic_write_text(args.json_out, json.dumps(result, default=_json_default))
    return result
