"""Writing files so that a reader never sees half of one.

Every report, table and metadata file of the project goes through here: the
text is written to a temporary file in the same folder and renamed over the
target, which is atomic on POSIX file systems. A crash leaves the old file (or
none), never a truncated one.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import tempfile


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
