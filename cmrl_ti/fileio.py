"""Atomic file writes: every artifact (scenes, shards, checkpoints, manifests, results) is written to a
temporary file beside its target, flushed to disk, then moved into place with ``os.replace``, so a reader or a
run killed at any moment never sees half a file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(f)`` with a binary file open on a temporary file beside ``path``, then replace ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` as UTF-8 (line endings as given) atomically."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))
