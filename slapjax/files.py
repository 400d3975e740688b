"""Writing files so that a reader never sees half of one.

Every report, table and metadata file of the project goes through here: the
text is written to a temporary file in the same folder and renamed over the
target, which is atomic on POSIX file systems. A crash leaves the old file (or
none), never a truncated one.

Storage failures (a full disk, a quota, a read-only or failing device) are one line too:
`writing(path, what)` turns any of them, whether an OSError or orbax/TensorStore's wrapped
ValueError ("RESOURCE_EXHAUSTED: ... No space left on device"), into a `StorageError` whose
message is "<path>: no space left on device (<what>)", and `QuietStorageLogs` keeps the
libraries' background threads from logging the same failure as pages of tracebacks.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import pathlib
import re
import tempfile

# errno -> how the one line says it; and the strerror texts that wrapped forms carry.
STORAGE_ERRNOS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EIO: "input/output error",
}
_STORAGE_TEXTS = {os.strerror(code): why for code, why in STORAGE_ERRNOS.items()}
_OS_CODE = re.compile(r"os_error_code='?(\d+)")


class StorageError(OSError):
    """Writing failed for want of storage; the message is the one line naming the path."""


def storage_reason(error: BaseException | None) -> str | None:
    """ "no space left on device" (or quota, read-only, I/O error) when `error` or one of its
    causes is such a failure, in any of its forms; None otherwise."""
    seen = 0
    while error is not None and seen < 10:
        if isinstance(error, StorageError):
            return str(error)
        if isinstance(error, OSError) and error.errno in STORAGE_ERRNOS:
            return STORAGE_ERRNOS[error.errno]
        text = str(error)
        for words, why in _STORAGE_TEXTS.items():
            if words in text:
                return why
        code = _OS_CODE.search(text)
        if code and int(code.group(1)) in STORAGE_ERRNOS:
            return STORAGE_ERRNOS[int(code.group(1))]
        error, seen = error.__cause__ or error.__context__, seen + 1
    return None


@contextlib.contextmanager
def writing(path, what: str):
    """Re-raises a storage failure inside the block as StorageError "<path>: <reason> (<what>)".

    Other errors pass unchanged; a StorageError from an inner `writing` keeps its message.
    """
    try:
        yield
    except StorageError:
        raise
    except Exception as e:
        reason = storage_reason(e)
        if reason is None:
            raise
        raise StorageError(f"{os.fspath(path)}: {reason} ({what})") from e


class QuietStorageLogs(logging.Filter):
    """Drops log records about a storage failure (the command reports it once, in one line).

    orbax logs a failed background save from each of its threads, with a traceback each;
    installed on the "absl" logger by `quiet_storage_logs`.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        if storage_reason(error) is not None:
            return False
        try:
            message = record.getMessage()
        except Exception:  # a malformed record is not ours to judge
            return True
        return not any(words in message for words in _STORAGE_TEXTS)


def quiet_storage_logs() -> None:
    """Installs `QuietStorageLogs` on the loggers orbax writes to (once)."""
    for name in ("absl", "orbax"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, QuietStorageLogs) for f in logger.filters):
            logger.addFilter(QuietStorageLogs())


@contextlib.contextmanager
def _temporary_sibling(path, suffix: str = ""):
    """Yields a temporary file name beside `path`; renames it over `path` if the block succeeds.

    On any failure the temporary file is removed and `path` is left as it was.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=folder, prefix=".tmp-", suffix=suffix or "-" + os.path.basename(path)
    )
    os.close(fd)
    try:
        yield tmp
        # mkstemp makes the file 0600; give it the mode a plain open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    """Writes `text` to `path` through a temporary sibling and a rename."""
    with _temporary_sibling(path) as tmp, open(tmp, "w") as f:
        f.write(text)


def atomic_write_bytes(path, data: bytes) -> None:
    """Writes `data` to `path` through a temporary sibling and a rename."""
    with _temporary_sibling(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_json(path, obj, *, indent: int | None = 2, sort_keys: bool = False) -> None:
    """`json.dumps(obj, indent=indent, sort_keys=sort_keys)` written atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys))


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def open_permissions(folder) -> None:
    """rwxr-xr-x folders and rw-r--r-- files under the umask, for all of `folder`.

    For folders built in a `tempfile.mkdtemp` sibling (created 0700) before being renamed
    into place: afterwards they read like folders made with `mkdir` and `open`.
    """
    umask = _umask()
    for path in [pathlib.Path(folder), *pathlib.Path(folder).rglob("*")]:
        os.chmod(path, (0o755 if path.is_dir() else 0o644) & ~umask)


def atomic_save_figure(fig, path, *, close: bool = True, **savefig_kwargs) -> None:
    """`fig.savefig(path, **savefig_kwargs)` through a temporary sibling and a rename.

    The format comes from `path`'s suffix (png when it has none); the figure is
    closed afterwards unless `close=False`.
    """
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".") or "png"
    try:
        with _temporary_sibling(path, suffix="." + fmt) as tmp:
            fig.savefig(tmp, format=fmt, **savefig_kwargs)
    finally:
        if close:
            import matplotlib.pyplot as plt

            plt.close(fig)
