"""Atomic file writes: a reader (or a SIGKILL) sees the old file or the new one, never half of either.

Every writer in the package (libraries, graph caches, records, reports) goes through
`atomic_write`: the content goes to a uniquely named temporary file in the target's
folder, is flushed and fsync'ed, and is renamed over the target (rename is atomic on
POSIX file systems, also across hosts on a shared one, where file locks are not reliable).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def atomic_write(path: str | os.PathLike, data: str | bytes | Callable[[BinaryIO], None]) -> Path:
    """Write `data` (text, bytes, or a function that writes into the open binary file it is given) to `path`.

    The folder must exist: creating missing folders silently hides a mistyped path.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
