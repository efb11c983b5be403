"""Atomic file writes: write a temporary file in the destination folder, then ``os.replace`` it."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from mapquality.errors import MapFormatError


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Open a temporary binary file next to ``path``; on success it replaces ``path`` atomically.

    A reader never sees a half-written file, and a failure leaves any previous file untouched (the
    temporary file is removed).

    Raises:
        MapFormatError: the destination folder does not exist or cannot be written to, or
            ``path`` is a folder.
    """
    dest = Path(path)
    if dest.is_dir():
        raise MapFormatError(f"cannot write {dest}: expected a file path, found a folder")
    folder = dest.parent if str(dest.parent) else Path(".")
    if not folder.is_dir():
        raise MapFormatError(f"cannot write {dest}: folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=folder)
    except PermissionError:  # named by the file asked for, not the temporary one beside it
        raise MapFormatError(f"cannot write {dest}: folder {folder} is not writable") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
