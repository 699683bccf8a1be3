"""Output-path confinement: products are written only inside the configured directory."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["confined_path", "atomic_write_bytes", "atomic_write_text"]


def confined_path(output_dir: str | Path, name: str | Path) -> Path:
    """``output_dir / name``, refusing any name that would land outside ``output_dir``
    (absolute paths, ``..``, symlinks pointing out). Raises ValueError."""
    base = Path(output_dir).resolve()
    candidate = (base / Path(name)).resolve()
    if candidate != base and base not in candidate.parents:
        raise ValueError(f"output path {str(name)!r} escapes the output directory {base}")
    return candidate


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write via a temporary file in the same directory and ``os.replace`` (atomic on
    POSIX): a reader, or a restart after ``kill -9``, sees the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))
