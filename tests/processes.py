"""Linux process helpers for the tests that kill a command and look for what it left running
(tests/test_reliability_train.py, tests/test_reliability_orphans.py): read from /proc."""

from __future__ import annotations

from pathlib import Path


def children(pid: int) -> set[int]:
    """The direct children of `pid` (every thread's), empty once it is gone."""
    out = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out.update(int(c) for c in (task / "children").read_text().split())
        except OSError:
            pass
    return out


def descendants(pid: int) -> set[int]:
    """Every process below `pid`: a fork server's workers are its grandchildren."""
    seen, todo = set(), [pid]
    while todo:
        for child in children(todo.pop()):
            if child not in seen:
                seen.add(child)
                todo.append(child)
    return seen


def running(pid: int) -> bool:
    """Alive and not a zombie (an exited orphan may wait for a reaper that never comes)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    state = next(line for line in status.splitlines() if line.startswith("State:"))
    return "Z" not in state.split()[1]
