"""Messages and records of the obstacle detection node (MarkerArray, OccupancyGrid, clouds).

Kept apart from the node so the conversions are unit-testable: the node wires
topics and calls these.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.msgs.pointcloud2 import create_cloud_from_array, xyz_columns
from lidar_registration.obstacles import Detection, ObstacleDetectionConfig

__all__ = [
    "cloud_column",
    "cloud_xyz32",
    "cluster_cloud",
    "grid_message",
    "make_marker",
    "markers_message",
    "subset_cloud",
]

_COLORS = np.array([
    [0.90, 0.10, 0.10], [0.10, 0.60, 0.90], [0.20, 0.80, 0.20], [0.95, 0.60, 0.05],
    [0.60, 0.20, 0.80], [0.00, 0.75, 0.75], [0.85, 0.85, 0.10], [0.90, 0.40, 0.60],
])


def _quat_yaw(yaw: float) -> Any:
    return msgs.get_type("geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def _pose(x: float, y: float, z: float, yaw: float = 0.0) -> Any:
    return msgs.get_type("geometry_msgs/msg/Pose")(
        position=msgs.get_type("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=float(z)),
        orientation=_quat_yaw(float(yaw)))


_EMPTY: dict[str, Any] = {}


def _empty_parts() -> dict[str, Any]:
    """The never-changing sub-messages every marker carries (built once, shared: a message
    is only read when it is serialised)."""
    if not _EMPTY:
        T = msgs.get_type
        _EMPTY["lifetime"] = T("builtin_interfaces/msg/Duration")(sec=0, nanosec=0)
        _EMPTY["texture"] = T("sensor_msgs/msg/CompressedImage")(
            header=msgs.make_header(0, ""), format="", data=np.zeros(0, np.uint8))
        _EMPTY["mesh_file"] = T("visualization_msgs/msg/MeshFile")(
            filename="", data=np.zeros(0, np.uint8))
        _EMPTY["types"] = (T("visualization_msgs/msg/Marker"), T("geometry_msgs/msg/Vector3"),
                           T("std_msgs/msg/ColorRGBA"))
    return _EMPTY


def _shared(kind: str, values: tuple) -> Any:
    """A ``Vector3`` (``kind`` "scale"), ``ColorRGBA`` ("color") or ``Pose`` ("pose", of
    ``(x, y, z, yaw)``) of these values, built once and shared by every marker that has
    them (the constant scales, colours and the origin pose: like :func:`_empty_parts`, a
    message is only read)."""
    key = (kind, values)
    part = _SHARED.get(key)
    if part is None:
        if len(_SHARED) > 4096:
            _SHARED.clear()
        _marker_t, vector_t, color_t = _empty_parts()["types"]
        if kind == "scale":
            part = vector_t(x=values[0], y=values[1], z=values[2])
        elif kind == "color":
            part = color_t(r=values[0], g=values[1], b=values[2], a=values[3])
        else:
            part = _pose(*values)
        _SHARED[key] = part
    return part


_SHARED: dict[tuple, Any] = {}


def make_marker(header: Any, ns: str, marker_id: int, marker_type: int, action: int,
                pose: Any = None, scale: tuple[float, float, float] = (1.0, 1.0, 1.0),
                rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0), text: str = "",
                points: list | None = None, shared_scale: bool = False) -> Any:
    """A ``visualization_msgs/Marker`` with every field set (rosbags needs them all).

    The colour (a few values) is a shared sub-message, and so is the scale with
    ``shared_scale`` (a constant one: not a box's size, which would only fill the cache)."""
    e = _empty_parts()
    marker_t, vector_t, _color_t = e["types"]
    sc = (float(scale[0]), float(scale[1]), float(scale[2]))
    return marker_t(
        header=header, ns=ns, id=int(marker_id), type=int(marker_type), action=int(action),
        pose=pose if pose is not None else _shared("pose", (0.0, 0.0, 0.0, 0.0)),
        scale=_shared("scale", sc) if shared_scale else vector_t(x=sc[0], y=sc[1], z=sc[2]),
        color=_shared("color", (float(rgba[0]), float(rgba[1]), float(rgba[2]),
                                float(rgba[3]))),
        lifetime=e["lifetime"], frame_locked=False, points=points or [], colors=[],
        texture_resource="", texture=e["texture"], uv_coordinates=[], text=text,
        mesh_resource="", mesh_file=e["mesh_file"], mesh_use_embedded_materials=False)


def markers_message(header: Any, det: Detection, det_track: np.ndarray,
                    velocities: np.ndarray, confirmed: np.ndarray,
                    stale_ids: list[int]) -> Any:
    """MarkerArray: per detection a box (ns ``boxes``), its track id text (``ids``) and a
    velocity arrow (``velocity``, confirmed tracks only), all with the track id as marker
    id; DELETE markers (all three namespaces) for ``stale_ids``.

    ``velocities`` (K, 2) in the cloud frame, ``confirmed`` (K,) bool.
    """
    M = msgs.get_type("visualization_msgs/msg/Marker")
    P = msgs.get_type("geometry_msgs/msg/Point")
    out = []
    for k in range(det.n_objects):
        tid = int(det_track[k])
        c, s, yaw = det.centers[k], det.sizes[k], float(det.yaws[k])
        rgb = _COLORS[tid % len(_COLORS)]
        alpha = 0.6 if confirmed[k] else 0.25
        out.append(make_marker(header, "boxes", tid, M.CUBE, M.ADD, _pose(*c, yaw),
                               (max(s[0], 0.05), max(s[1], 0.05), max(s[2], 0.05)),
                               (*rgb, alpha)))
        out.append(make_marker(header, "ids", tid, M.TEXT_VIEW_FACING, M.ADD,
                               _pose(c[0], c[1], c[2] + 0.5 * s[2] + 0.4), (0.0, 0.0, 0.6),
                               (1.0, 1.0, 1.0, 1.0), text=str(tid), shared_scale=True))
        if confirmed[k]:
            v = velocities[k]
            start = P(x=float(c[0]), y=float(c[1]), z=float(c[2]))
            end = P(x=float(c[0] + v[0]), y=float(c[1] + v[1]), z=float(c[2]))
            out.append(make_marker(header, "velocity", tid, M.ARROW, M.ADD, None,
                                   (0.15, 0.3, 0.3), (1.0, 1.0, 0.0, 1.0), points=[start, end],
                                   shared_scale=True))
    for tid in stale_ids:
        for ns in ("boxes", "ids", "velocity"):
            out.append(make_marker(header, ns, int(tid), M.CUBE, M.DELETE, shared_scale=True))
    return msgs.get_type("visualization_msgs/msg/MarkerArray")(markers=out)


def grid_message(header: Any, det: Detection, config: ObstacleDetectionConfig,
                 ground_z_m: float) -> Any:
    """``nav_msgs/OccupancyGrid`` of the elevation-grid labels.

    OccupancyGrid cells are square: the 0.6 x 0.4 m cells are repeated onto a
    resolution of their greatest common divisor (0.2 m by default). Values: -1 no
    point, 0 free, 50 rejected obstacle cell, 100 object cell. Row-major with x along
    the width; origin at the grid's rear-right corner at road height ``ground_z_m``.
    """
    cm_l = int(round(config.cell_length_m * 100))
    cm_w = int(round(config.cell_width_m * 100))
    res_cm = math.gcd(cm_l, cm_w) or 1
    rx, ry = cm_l // res_cm, cm_w // res_cm
    # (nx, ny) -> rows along y, columns along x
    up = np.repeat(np.repeat(det.grid, rx, axis=0), ry, axis=1).T
    info = msgs.get_type("nav_msgs/msg/MapMetaData")(
        map_load_time=header.stamp, resolution=res_cm / 100.0, width=int(up.shape[1]),
        height=int(up.shape[0]), origin=_pose(config.x_min_m, -config.lateral_m, ground_z_m))
    return msgs.get_type("nav_msgs/msg/OccupancyGrid")(
        header=header, info=info, data=np.ascontiguousarray(up, dtype=np.int8).reshape(-1))


def cloud_xyz32(points: np.ndarray) -> np.ndarray:
    """(N, 3) float32 x, y, z of ``read_points``' array, column-major
    (:func:`~lidar_registration.msgs.pointcloud2.xyz_columns`): the detector works on
    columns."""
    return xyz_columns(points, np.float32)


def cloud_column(points: np.ndarray, name: str) -> np.ndarray:
    """A field of ``read_points``' array as a contiguous copy (the same values and dtype;
    later gathers of a contiguous column are about twice as fast as of a strided one)."""
    return np.ascontiguousarray(points[name])


def subset_cloud(header: Any, array: np.ndarray, mask: np.ndarray,
                 is_dense: bool | None = None) -> Any:
    """PointCloud2 of the points of structured ``array`` selected by ``mask`` (all fields
    of the input kept). ``is_dense``: the caller knows the selected points are all finite
    (True) or not; None: tested.

    A flat array with contiguous points (``read_points``' view of a cloud without row
    padding) has its selected points taken as raw rows of bytes (several times faster
    than numpy's structured copy, which also leaves the bytes of padding between fields
    uninitialised; here they are the input's)."""
    a = np.asarray(array)
    isz = a.dtype.itemsize
    m = np.asarray(mask)
    if (a.dtype.names is not None and a.ndim == 1 and a.size and isz > 0
            and a.flags.c_contiguous and m.dtype == bool and m.shape == a.shape):
        rows = np.take(a.view(np.uint8).reshape(a.size, isz), np.flatnonzero(m), axis=0)
        return create_cloud_from_array(header, rows.view(a.dtype).reshape(-1),
                                       is_dense=is_dense)
    return create_cloud_from_array(header, np.ascontiguousarray(a[mask]), is_dense=is_dense)


def cluster_cloud(header: Any, points: np.ndarray, cluster: np.ndarray, track_id: np.ndarray,
                  extra: dict[str, np.ndarray] | None = None,
                  is_dense: bool | None = None) -> Any:
    """PointCloud2 of obstacle points: x, y, z float32, ``cluster`` int32 (object index in
    this frame), ``track_id`` int32 (stable tracker id), plus ``extra`` float32 fields
    (``is_dense`` as in :func:`subset_cloud`)."""
    extra = extra or {}
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("cluster", "<i4"), ("track_id", "<i4")]
    dt += [(k, "<f4") for k in extra]
    arr = np.zeros(points.shape[0], dtype=dt)
    arr["x"], arr["y"], arr["z"] = points[:, 0], points[:, 1], points[:, 2]
    arr["cluster"] = cluster
    arr["track_id"] = track_id
    for k, v in extra.items():
        arr[k] = v
    return create_cloud_from_array(header, arr, is_dense=is_dense)
