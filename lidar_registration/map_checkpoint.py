"""Checkpoint / resume of the map building node's state (on lidar_registration.checkpoint).

What is saved (``mapper_state``): the voxel map's points with their tags (keyframe index)
and dynamic flags, its origin, the correction ``C`` and its covariance ``P``, the keyframe
path, the last corrected poses (constant-velocity prediction), the per-scan records
(products after a restart include the scans before it), the distance driven and the last
stamp. Restoring (``restore_mapper``) re-inserts the points through the public
``VoxelHashMap.insert`` (at most ``max_points_per_voxel`` per voxel, so the content is the
same) into a fresh Mapper.

:class:`MapCheckpointer` is what the node uses: the ``checkpoint_path`` parameter (resolved
inside ``output_dir``, or the working directory when that is empty, with
``paths.confined_path``: a path escaping it is refused and checkpointing disabled, said on
``/diagnostics``), ``checkpoint_interval_s`` (data time between saves; 0 = only at
finalize), resume at start.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration.checkpoint import load_checkpoint, save_checkpoint
from lidar_registration.paths import confined_path

__all__ = ["FORMAT", "mapper_state", "restore_mapper", "MapCheckpointer"]

log = logging.getLogger(__name__)

FORMAT = "lidar_registration.map_building/1"


def mapper_state(mapper: Any, stamp_ns: int | None = None) -> dict[str, Any]:
    """The resumable state of a :class:`lidar_registration.mapping.Mapper`."""
    vm = mapper.map
    pts, tags = vm.points_with_tags()
    try:  # the dynamic flags have no public getter: same order as points_with_tags()
        slots = np.arange(vm._n_slots)
        dyn = vm._dynamic[slots][vm._valid(slots)]
    except AttributeError:
        dyn = np.zeros(len(pts), bool)
    path = mapper.path
    hist = getattr(mapper, "_T_hist", [])
    recs = mapper.records
    state: dict[str, Any] = {
        "format": FORMAT,
        "saved_wall_time": time.time(),
        "stamp_ns": int(stamp_ns) if stamp_ns is not None else None,
        "map_points": np.asarray(pts, np.float64).reshape(-1, 3),
        "map_tags": np.asarray(tags, np.int32).reshape(-1),
        "map_dynamic": np.asarray(dyn, bool).reshape(-1),
        "map_origin": (np.asarray(vm.origin, float) if vm.origin is not None
                       else np.full(3, np.nan)),
        "voxel_size_m": float(vm.config.voxel_size_m),
        "C": np.asarray(mapper.C, float), "P": np.asarray(mapper.P, float),
        "path_stamps_ns": np.array([t for t, _ in path], np.int64),
        "path_T": np.array([T for _, T in path], float).reshape(-1, 4, 4),
        "hist_stamps_ns": np.array([t for t, _ in hist], np.int64),
        "hist_T": np.array([T for _, T in hist], float).reshape(-1, 4, 4),
        "records": [r.as_dict() for r in recs],
        "records_T": np.array([r.T_map_base for r in recs], float).reshape(-1, 4, 4),
        "n_scans": int(getattr(mapper, "_n_scans", len(recs))),
        "last_stamp_ns": getattr(mapper, "_last_stamp", None),
        "distance_m": float(getattr(mapper, "distance_m", 0.0)),
    }
    return state


def restore_mapper(mapper: Any, state: dict[str, Any]) -> int:
    """Load ``state`` into a fresh ``mapper``; returns the number of map points restored.
    Raises ValueError when the state is of another format or voxel size."""
    from lidar_registration.mapping import ScanRecord

    if state.get("format") != FORMAT:
        raise ValueError(f"checkpoint format {state.get('format')!r}, expected {FORMAT!r}")
    if abs(float(state["voxel_size_m"]) - float(mapper.map.config.voxel_size_m)) > 1e-12:
        raise ValueError(f"checkpoint voxel size {state['voxel_size_m']} != "
                         f"{mapper.map.config.voxel_size_m}")
    vm = mapper.map
    origin = np.asarray(state["map_origin"], float)
    if np.all(np.isfinite(origin)):
        vm.origin = origin
    pts = np.asarray(state["map_points"], float)
    tags = np.asarray(state["map_tags"], np.int64)
    dyn = np.asarray(state["map_dynamic"], bool)
    n = 0
    for tag in np.unique(tags):
        sel = tags == tag
        n += vm.insert(pts[sel], tag=int(tag), dynamic=dyn[sel])
    mapper.C = np.asarray(state["C"], float).copy()
    mapper.P = np.asarray(state["P"], float).copy()
    mapper.path = [(int(t), T.copy()) for t, T in zip(state["path_stamps_ns"],
                                                        state["path_T"])]
    if hasattr(mapper, "_T_hist"):
        mapper._T_hist = [(int(t), T.copy()) for t, T in zip(state["hist_stamps_ns"],
                                                               state["hist_T"])]
    fields = set(ScanRecord.__dataclass_fields__)
    mapper.records = [ScanRecord(**{k: v for k, v in d.items() if k in fields},
                                 T_map_base=T.copy())
                      for d, T in zip(state["records"], state["records_T"])]
    if hasattr(mapper, "_n_scans"):
        mapper._n_scans = int(state["n_scans"])
    if hasattr(mapper, "_last_stamp") and state.get("last_stamp_ns") is not None:
        mapper._last_stamp = int(state["last_stamp_ns"])
    mapper.distance_m = float(state["distance_m"])
    # the registration target is rebuilt from the restored map at the next scan
    if hasattr(mapper, "_target"):
        mapper._target = None
        mapper._target_scan = -10**9
    return n


class MapCheckpointer:
    """Periodic atomic checkpoints of a map building node, and resume at start."""

    def __init__(self, node: Any, path_param: str, interval_s: float,
                 output_dir: str = "") -> None:
        self.node = node
        self.interval_s = float(interval_s)
        self.path: Path | None = None
        self.saves = 0
        self.resumed_points = 0
        self.status = "disabled"
        self.last_error = ""
        if not path_param:
            return
        base = Path(output_dir) if output_dir else Path.cwd()
        try:
            self.path = confined_path(base, path_param)
        except ValueError as exc:
            self.status = "refused"
            self.last_error = str(exc)
            log.error("checkpoint_path refused: %s", exc)
            node.get_logger().error(f"checkpoint_path refused: {exc}")
            return
        self.status = "enabled"
        state = load_checkpoint(self.path)
        if state is not None:
            try:
                self.resumed_points = restore_mapper(node.mapper, state)
                self.status = "resumed"
                node.get_logger().info(f"resumed from checkpoint {self.path}: "
                                       f"{self.resumed_points} map points, "
                                       f"{len(node.mapper.records)} scans")
                if state.get("last_stamp_ns") is not None:
                    node.last_stamp_ns = int(state["last_stamp_ns"])
            except (ValueError, KeyError, TypeError) as exc:
                self.last_error = f"checkpoint not resumable: {exc}"
                node.get_logger().error(f"{self.last_error} ({self.path}): starting empty")
        if self.interval_s > 0:
            node.create_timer(self.interval_s, self.save)

    def save(self) -> None:
        """Write a checkpoint now (a failure is logged and shown, the node keeps going)."""
        if self.path is None or self.status == "refused":
            return
        try:
            save_checkpoint(self.path, mapper_state(self.node.mapper,
                                                    getattr(self.node, "last_stamp_ns", None)))
            self.saves += 1
            self.last_error = ""
        except (OSError, ValueError) as exc:
            self.last_error = f"checkpoint write failed: {exc}"
            self.node.get_logger().error(self.last_error, throttle_duration_sec=10.0)
        self.diagnostics()

    def diagnostics(self) -> None:
        d = self.node.diagnostics
        d.set("checkpoint", self.status)
        if self.path is not None:
            d.set("checkpoint_saves", self.saves)
        if self.resumed_points:
            d.set("checkpoint_resumed_points", self.resumed_points)
        if self.last_error:
            d.set("checkpoint_error", self.last_error)
