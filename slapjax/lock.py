"""One writer per run folder: an exclusive lock held for as long as a command writes there.

    with lock.RunLock(workdir, "train"):   # LockError when another process holds it
        ...                                  # train, save, append metrics

Two trainers on one `--workdir` (or two `adapt` on one `--out`) would interleave
metrics.jsonl and save each other's steps half. The lock is `flock` on `FOLDER/LOCK`, a file
that also names its holder (host, PID, command, since when) so that the refusal can say who
it is. The kernel drops a `flock` when its process ends, kill -9 included, so a lock whose
holder is gone is free: the file it left names a dead PID and is taken over with a message.
The holder removes the file on release. Only a holder on another host cannot be checked for
life (a network file system may not carry `flock` between hosts): its lock is refused,
naming the file to remove by hand once that process is known to be gone.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

LOCK = ".slapjax.lock"


class LockError(RuntimeError):
    """The folder is in use by another writer; the message names it."""


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _holder(info: dict) -> str:
    return (
        f"pid {info.get('pid', '?')} on host {info.get('host', '?')}"
        f" ({info.get('command', '?')}, since {info.get('since', '?')})"
    )


def _read(fd: int) -> dict:
    try:
        text = os.pread(fd, 1 << 16, 0).decode()
        info = json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


class RunLock:
    """The exclusive lock of `folder` (made if missing) for the command `what`.

    `acquire` raises LockError naming the holder when another live process holds it; a lock
    left by a dead process of this host is taken over, said through `say`. `release` (also
    on leaving the `with` block) removes the lock file.
    """

    def __init__(self, folder, what: str, say: Callable[[str], None] = _say):
        self.folder, self.what, self.say = Path(folder).absolute(), what, say
        self.path = self.folder / LOCK
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        if self._fd is not None:
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = _read(fd)
                os.close(fd)
                raise LockError(
                    f"{self.folder}: in use by another writer, {_holder(info)}; it holds "
                    f"{self.path}. Wait for it to end or stop it, or use another folder"
                ) from None
            # The holder before us may have removed the file between our open and our
            # flock: then we hold a lock on a name nobody sees. Start again on the new file.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read(fd)
        try:
            self._check_previous(previous)
        except LockError:
            os.close(fd)
            raise
        mine = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "command": self.what,
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(mine).encode(), 0)
        self._fd = fd
        return self

    def _check_previous(self, info: dict) -> None:
        """The lock was free: say whose lock it was, unless it was released cleanly."""
        if not info or info.get("pid") == os.getpid():
            return
        host, pid = info.get("host"), info.get("pid")
        if host != socket.gethostname():
            raise LockError(
                f"{self.folder}: locked by {_holder(info)}, which this host cannot check; "
                f"if that process is gone, remove {self.path} and run again"
            )
        why = "is gone" if not (isinstance(pid, int) and _alive(pid)) else "no longer holds it"
        self.say(f"{self.folder}: taking over the stale lock of {_holder(info)}: it {why}")

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.unlink(self.path)  # while still held: nobody can take the old file meanwhile
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
