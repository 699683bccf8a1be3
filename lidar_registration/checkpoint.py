"""Atomic checkpoints: a state of numpy arrays and JSON metadata, safe against ``kill -9``.

File format (one file per checkpoint, version 1)::

    b"LRCKPT1\\n"            8-byte magic
    uint64 little-endian     payload length in bytes
    32 bytes                 SHA-256 of the payload
    payload                  an ``.npz`` (numpy.savez, no pickle) holding every array of the
                             state, plus ``__meta__``: the UTF-8 JSON of the other entries

``save_checkpoint`` writes through :func:`lidar_registration.paths.atomic_write_bytes`
(temporary file in the same directory, ``fsync``, ``os.replace``), so the file on disk is
always either the previous complete checkpoint or the new complete one. ``load_checkpoint``
verifies magic, length and checksum and returns ``None`` (logged) for a missing, truncated
or corrupt file: a restarted node then starts empty instead of crashing or resuming from a
half-written state.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration.paths import atomic_write_bytes

__all__ = ["MAGIC", "save_checkpoint", "load_checkpoint", "stale_temp_files"]

log = logging.getLogger(__name__)

MAGIC = b"LRCKPT1\n"
_HEADER = struct.Struct("<Q32s")
_META_KEY = "__meta__"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):  # numpy scalars inside the metadata (np.bool_, np.float64)
        return o.item()
    if isinstance(o, np.ndarray) and not o.dtype.hasobject:
        return o.tolist()
    raise TypeError(f"Object of type {type(o).__name__} is not JSON serializable")


def _encode(state: dict[str, Any]) -> bytes:
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for key, value in state.items():
        if not isinstance(key, str) or not key or key == _META_KEY:
            raise ValueError(f"checkpoint key {key!r} is not a usable name")
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                raise ValueError(f"checkpoint array {key!r} has dtype object (not storable "
                                 "without pickle)")
            arrays[key] = value
        else:
            meta[key] = value
    try:
        meta_json = json.dumps(meta, allow_nan=True, default=_json_default)
    except TypeError as exc:
        raise ValueError(f"checkpoint metadata is not JSON-serialisable: {exc}") from exc
    buf = io.BytesIO()
    np.savez(buf, **arrays, **{_META_KEY: np.frombuffer(meta_json.encode(), np.uint8)})
    payload = buf.getvalue()
    return MAGIC + _HEADER.pack(len(payload), hashlib.sha256(payload).digest()) + payload


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` atomically to ``path``.

    ``state`` maps names to numpy arrays (any non-object dtype, stored exactly) or to
    JSON-serialisable values (numbers, strings, lists, dicts). Raises ``ValueError`` for a
    state that cannot be stored (object arrays, non-JSON metadata) and ``OSError`` when the
    write fails; in both cases the previous checkpoint on disk is untouched. Temporary
    files left behind by a writer killed mid-write are removed after a successful write.
    """
    path = Path(path)
    data = _encode(state)
    atomic_write_bytes(path, data)
    for tmp in stale_temp_files(path):
        try:
            tmp.unlink()
        except OSError:
            pass
    return path


def stale_temp_files(path: str | Path) -> list[Path]:
    """Temporary files of ``atomic_write_bytes`` for ``path`` (left by a killed writer)."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{path.name}.*.tmp"))


def load_checkpoint(path: str | Path) -> dict[str, Any] | None:
    """The state saved at ``path``, or ``None`` when the file is missing, truncated or
    corrupt (the reason is logged: info for missing, warning otherwise). Arrays come back
    as numpy arrays with their dtype and shape, metadata as the JSON values."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        log.info("no checkpoint at %s: starting empty", path)
        return None
    except OSError as exc:
        log.warning("checkpoint %s unreadable (%s): starting empty", path, exc)
        return None
    head = len(MAGIC) + _HEADER.size
    if len(raw) < head or raw[:len(MAGIC)] != MAGIC:
        log.warning("checkpoint %s is not a checkpoint file (bad magic): ignored", path)
        return None
    length, digest = _HEADER.unpack_from(raw, len(MAGIC))
    payload = raw[head:]
    if len(payload) != length:
        log.warning("checkpoint %s truncated (%d of %d payload bytes): ignored", path,
                    len(payload), length)
        return None
    if hashlib.sha256(payload).digest() != digest:
        log.warning("checkpoint %s checksum mismatch: ignored", path)
        return None
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
            state: dict[str, Any] = {k: npz[k] for k in npz.files if k != _META_KEY}
            meta = json.loads(bytes(npz[_META_KEY]).decode()) if _META_KEY in npz.files \
                else {}
    except (ValueError, OSError, KeyError, UnicodeDecodeError, zipfile.BadZipFile) as exc:
        log.warning("checkpoint %s undecodable (%s): ignored", path, exc)
        return None
    if not isinstance(meta, dict):
        log.warning("checkpoint %s metadata is not an object: ignored", path)
        return None
    state.update(meta)
    return state
