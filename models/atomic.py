"""Atomic file writes for every layer: a temp file beside the target, flushed to disk, then renamed onto
it, so a crash or kill -9 leaves the old file or the new one, never half of one. A killed writer leaves
at most a ``.<name>.<random>.tmp`` file, which :func:`remove_stale_temp_files` deletes. Standard library
only (the worker in a side venv uses it)."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """``with atomic_open(p) as f: ...``: ``f`` is the temp file (``"wb"`` or ``"w"``); when the block ends
    without an error it is fsynced and renamed onto ``p`` (parents made), when it raises it is removed."""
    if mode not in ("wb", "w"):
        raise ValueError(f"mode {mode!r}: 'wb' or 'w'")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` (text is UTF-8) to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return Path(path)


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Delete the temp files of :func:`atomic_open` (``.<name>.*.tmp``) a killed process left in ``folder``
    and below."""
    gone = []
    for p in Path(folder).rglob(".*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone
