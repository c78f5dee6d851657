"""Crash-safe file writes: write to a temp file in the same directory, fsync, then rename.

Readers (including concurrent workers on one data root) see either the old file or the whole new one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", perms: int | None = None, fsync: bool = True
                ) -> Iterator[IO]:
    """Open a temp file next to ``path``; on clean exit it replaces ``path`` atomically. ``perms``: the new file's
    mode (e.g. 0o600 for a key: it is never readable by others, not even briefly); ``fsync=False`` for bulk files
    whose durability another, fsynced marker file carries."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600; keep the replaced file's mode, else the usual 0644 (others read eval/, data/)
        if perms is None:
            try:
                perms = path.stat().st_mode & 0o777
            except FileNotFoundError:
                perms = 0o644
        os.fchmod(fd, perms)
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, perms: int | None = None, fsync: bool = True) -> None:
    with atomic_open(path, "wb", perms, fsync) as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def remove_stale_temps(directory: str | os.PathLike, names: tuple[str, ...]) -> int:
    """Remove temp files that a process killed mid-write left next to ``names`` in ``directory`` (call at start,
    when no writer of those files runs). Returns how many were removed."""
    removed = 0
    d = Path(directory)
    for name in names:
        for p in d.glob(f".{name}.*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed += 1
    return removed
