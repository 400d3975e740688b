"""Two reports, or two runs' metrics, compared in every number: paths and seconds aside.

    python -m experiments.orchestrate.compare_reports runs/a/report.json runs/b/report.json
    python -m experiments.orchestrate.compare_reports A/metrics.jsonl B/metrics.jsonl
    python -m experiments.orchestrate.compare_reports A_FOLDER B_FOLDER   # their *.json, *.jsonl

A refactor proves itself by changing no number: this walks both JSON documents (a .jsonl
file is the list of its lines; a folder, every .json and .jsonl file directly in it that
either side has) and prints each place where they differ, by its path (`cells.unseen.mean`,
`[12].loss`), then one line of totals. Numbers are equal only when exactly equal (NaN equals
NaN), unless --rtol is given; other values (strings, booleans, null, the keys of an object,
the length of a list) are compared as they are.

Left out, and counted: timings, i.e. every field whose key is one of `TIMING_KEYS` or ends in
one of `TIMING_SUFFIXES` (seconds, `steps_per_s`, `predict_ms`, `stream_time`, `wall_s`, ...:
they follow the machine's load, not the method), with all it holds; and paths, i.e. strings
that name a file or folder (absolute, or holding a '/'), which follow where a run was made.
`--ignore REGEX` leaves out more, matched against the dotted path.

Exit status: 0 when the two agree, 1 when they differ, 2 when an input cannot be read.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field

# Keys (of any object, at any depth) whose values are timings.
TIMING_KEYS = frozenset(
    {"seconds", "step_seconds", "total_seconds", "stream_seconds", "update_seconds",
     "update_p99_max", "predict_p99_max", "latency", "predict_ms", "predict_ms_all",
     "stream_time", "time", "elapsed", "timestamp", "when", "date"}
)  # fmt: skip
TIMING_SUFFIXES = ("_s", "_ms", "_seconds", "_time", "_timestamp")


class InputError(ValueError):
    """An input that is not there or not JSON; the message names the file."""


@dataclass
class Comparison:
    differences: list[str] = field(default_factory=list)
    numbers: int = 0  # compared
    timings: int = 0  # fields left out as timings
    paths: int = 0  # strings left out as paths
    ignored: int = 0  # fields left out by --ignore


def is_timing(key: str) -> bool:
    return key in TIMING_KEYS or key.endswith(TIMING_SUFFIXES)


def is_path(value) -> bool:
    return isinstance(value, str) and (os.path.isabs(value) or "/" in value)


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _equal_numbers(a, b, rtol: float) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if a == b:
        return True
    return rtol > 0 and math.isclose(a, b, rel_tol=rtol, abs_tol=0.0)


def _join(where: str, key) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else str(key)


def compare(a, b, *, rtol: float = 0.0, ignore: list[str] = (), where: str = "", into=None):
    """Every difference between the JSON values `a` and `b`, in a `Comparison`."""
    out = Comparison() if into is None else into
    patterns = [re.compile(p) for p in ignore]

    def walk(a, b, where):
        if any(p.search(where) for p in patterns):
            out.ignored += 1
            return
        if isinstance(a, dict) and isinstance(b, dict):
            for key in sorted(set(a) | set(b), key=str):
                here = _join(where, key)
                if is_timing(str(key)):
                    out.timings += 1
                elif key not in a or key not in b:
                    side = "first" if key in a else "second"
                    out.differences.append(f"{here}: only in the {side}")
                else:
                    walk(a[key], b[key], here)
        elif isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                out.differences.append(f"{where}: {len(a)} items != {len(b)} items")
            for i, (x, y) in enumerate(zip(a, b, strict=False)):
                walk(x, y, _join(where, i))
        elif _number(a) and _number(b):
            out.numbers += 1
            if not _equal_numbers(a, b, rtol):
                out.differences.append(f"{where}: {a!r} != {b!r}")
        elif is_path(a) and is_path(b):
            out.paths += 1
        elif a != b or type(a) is not type(b):
            out.differences.append(f"{where}: {_show(a)} != {_show(b)}")

    walk(a, b, where)
    return out


def _show(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 80 else text[:77] + "..."


def load(path) -> object:
    """A .json file's value, or a .jsonl file's lines as a list."""
    try:
        with open(path) as f:
            if str(path).endswith(".jsonl"):
                return [json.loads(line) for line in f if line.strip()]
            return json.load(f)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    except ValueError as e:
        raise InputError(f"{path}: not JSON ({e})") from None


def pairs(a: str, b: str) -> Iterator[tuple[str, str | None, str | None]]:
    """(name, first path, second path) to compare: the two files, or the folders' files."""
    if os.path.isdir(a) != os.path.isdir(b):
        raise InputError(f"{a} and {b}: one is a folder, the other is not")
    if not os.path.isdir(a):
        yield "", a, b
        return

    def listed(folder):
        return {n for n in os.listdir(folder) if n.endswith((".json", ".jsonl"))}

    names = listed(a) | listed(b)
    if not names:
        raise InputError(f"{a} and {b}: no .json or .jsonl file in either")
    for name in sorted(names):
        first, second = os.path.join(a, name), os.path.join(b, name)
        yield (
            name,
            (first if os.path.exists(first) else None),
            (second if os.path.exists(second) else None),
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.orchestrate.compare_reports",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("first", help="a report.json, navigation.json, metrics.jsonl or folder")
    parser.add_argument("second", help="the same from the other run")
    parser.add_argument(
        "--rtol", type=float, default=0.0, help="relative tolerance for numbers (default exact)"
    )
    parser.add_argument(
        "--ignore", action="append", default=[], metavar="REGEX",
        help="also leave out fields whose dotted path matches (repeatable)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    result = Comparison()
    try:
        for name, a, b in pairs(args.first, args.second):
            if a is None or b is None:
                result.differences.append(f"{name}: only in {args.first if a else args.second}")
                continue
            compare(load(a), load(b), rtol=args.rtol, ignore=args.ignore, where=name, into=result)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in result.differences:
        print(line)
    verdict = f"{len(result.differences)} differences" if result.differences else "identical"
    print(
        f"{verdict}: {result.numbers} numbers compared; left out {result.timings} timings, "
        f"{result.paths} paths" + (f", {result.ignored} by --ignore" if args.ignore else "")
    )
    return 1 if result.differences else 0


if __name__ == "__main__":
    sys.exit(main())
