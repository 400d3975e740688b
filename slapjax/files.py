"""Writing files so that a reader never sees half of one.

Every report, table and metadata file of the project goes through here: the
text is written to a temporary file in the same folder and renamed over the
target, which is atomic on POSIX file systems. A crash leaves the old file (or
none), never a truncated one.
"""

from __future__ import annotations

import json
import os
import tempfile


def atomic_write_text(path, text: str) -> None:
    """Writes `text` to `path` through a temporary sibling and a rename."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix="-" + os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        # mkstemp makes the file 0600; give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path, obj, *, indent: int | None = 2, sort_keys: bool = False) -> None:
    """`json.dumps(obj, indent=indent, sort_keys=sort_keys)` written atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys))
