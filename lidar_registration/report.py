"""The processing report: ``report.html`` (self-contained) plus its PNG pictures.

Built only from a run's outputs (``output.mcap``, ``summary.json``, the product
files), so it can be regenerated for any run directory:
``python -m lidar_registration.report RUN_DIR``.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import multiprocessing as mp
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PICTURES", "Pictures", "load_run_series", "picture_inputs", "start_pictures",
           "write_report"]

log = logging.getLogger(__name__)

_ODOM_TOPICS = ("/odometry/georeferenced", "/odometry/mapped", "/odom")
_MAP_TOPICS = ("/odometry/georeferenced", "/odometry/mapped")  # drawn over the map
_GNSS_TOPICS = ("/gnss/fix", "/odometry/georeferenced")  # the GNSS picture's
#: the topics of the report's time series (what :func:`load_run_series` reads)
SERIES_TOPICS = frozenset(_ODOM_TOPICS) | {"/gnss/fix", "/diagnostics"}


def load_run_series(run_dir: Path, topics: tuple[str, ...] | None = None,
                    messages: list[Any] | None = None) -> dict[str, Any]:
    """Time series from a run's ``output.mcap``: trajectories, fixes, diagnostics values.

    ``topics`` restricts what is read (default: :data:`SERIES_TOPICS`). ``messages``: the
    recorded messages of those topics (``BagMessage``, e.g. what ``process`` kept while
    recording), used instead of reading ``output.mcap`` again; the same series.
    """
    from lidar_registration import msgs
    from lidar_registration.io.bags import BagReader

    series: dict[str, Any] = {t: [] for t in _ODOM_TOPICS}
    series["fix"] = []
    series["diag"] = {}
    path = run_dir / "output.mcap"
    wanted = set(topics) if topics is not None else set(SERIES_TOPICS)
    if messages is not None:  # in the file's order: by log time, then as recorded
        source = sorted((m for m in messages if m.topic in wanted),
                        key=lambda m: m.log_time_ns)
    elif path.exists():
        source = BagReader(path).messages(topics=wanted)
    else:
        source = []
    for bm in source:
        msg = bm.message()
        if bm.topic in _ODOM_TOPICS:
            p = msg.pose.pose.position
            cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)
            series[bm.topic].append((msgs.stamp_to_ns(msg.header.stamp), p.x, p.y, p.z,
                                     float(np.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))))
        elif bm.topic == "/gnss/fix":
            cov = np.asarray(msg.position_covariance, float)
            sigma = float(np.sqrt(max(cov[0] + cov[4], 0.0))) if msg.position_covariance_type \
                else float("nan")
            series["fix"].append((msgs.stamp_to_ns(msg.header.stamp), int(msg.status.status),
                                  msg.latitude, msg.longitude, sigma))
        elif bm.topic == "/diagnostics":
            for st in msg.status:
                d = series["diag"].setdefault(st.name, [])
                vals = {}
                for kv in st.values:
                    try:
                        vals[kv.key] = float(kv.value)
                    except ValueError:
                        continue
                d.append((bm.log_time_ns, int(st.level), vals))
    for t in _ODOM_TOPICS:
        series[t] = np.asarray(series[t], float).reshape(-1, 5)
    series["fix"] = np.asarray(series["fix"], float).reshape(-1, 5)
    return series


def _fig_to_png(fig: Any, path: Path) -> Path:
    fig.tight_layout()  # cheaper than bbox_inches="tight", which draws the figure twice
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _map_points(run_dir: Path) -> np.ndarray | None:
    ply = run_dir / "map.ply"
    if not ply.exists():
        return None
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(ply)).points)


def height_raster(points_map: np.ndarray, max_cells: int = 700
                  ) -> tuple[np.ndarray, tuple[float, float, float, float], float]:
    """Top-down raster of the highest point per cell (NaN where empty), over all points.

    The cell is the larger of 0.2 m and the map's larger side / ``max_cells``. Returns the
    (rows = north, cols = east) grid, its extent (west, east, south, north) and the cell.
    """
    xy = points_map[:, :2]
    lo = xy.min(axis=0)
    span = np.maximum(xy.max(axis=0) - lo, 1e-6)
    cell = max(0.2, float(span.max()) / max_cells)
    shape = (int(span[1] // cell) + 1, int(span[0] // cell) + 1)
    ij = ((xy - lo) // cell).astype(np.int64)
    flat = ij[:, 1] * shape[1] + ij[:, 0]
    grid = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(grid, flat, points_map[:, 2])  # the highest point per cell
    grid[grid == -np.inf] = np.nan
    extent = (float(lo[0]), float(lo[0] + shape[1] * cell), float(lo[1]),
              float(lo[1] + shape[0] * cell))
    return grid.reshape(shape), extent, cell


def _map_tracks_xy(run_dir: Path, messages: list[Any] | None = None,
                   products_only: bool = False) -> dict[str, np.ndarray] | None:
    """The trajectories drawn over the map: the run's products ``trajectory.tum`` (the
    georeferenced trajectory) and ``trajectory_mapped.tum`` (after registration), east and
    north (N, 2); when the products are absent, the recording's odometry (from the kept
    ``messages``, else from ``output.mcap``, see :func:`load_run_series`;
    ``products_only``: None then, the recording is not written yet)."""
    from lidar_registration.georeference_products import read_trajectory_tum

    out: dict[str, np.ndarray] = {}
    for name, label in (("trajectory.tum", "georeferenced (trajectory.tum)"),
                        ("trajectory_mapped.tum", "mapped (trajectory_mapped.tum)")):
        path = run_dir / name
        if path.exists():
            try:
                T_map_base = read_trajectory_tum(path)[2]
            except (ValueError, IndexError):  # a damaged product: drawn without it
                continue
            if len(T_map_base):
                out[label] = T_map_base[:, :2, 3]
    if not out:
        if products_only:
            return None
        series = load_run_series(run_dir, topics=_MAP_TOPICS, messages=messages)
        for topic in _MAP_TOPICS:
            tr = series.get(topic)
            if tr is not None and len(tr):
                out[topic] = tr[:, 1:3]
    return out


#: what an early map picture returns when it needs the recording (see ``_plot_map``)
LATER = "later"
#: :meth:`Pictures.result` of a picture to draw here instead
FAILED = "failed"


def _plot_map(run_dir: Path, out: Path, messages: list[Any] | None = None,
              products_only: bool = False) -> Path | None | str:
    """The map picture; ``products_only``: :data:`LATER` instead when the trajectories
    are to come from the recording (no trajectory product), drawn once it is written."""
    import matplotlib.pyplot as plt

    tracks = _map_tracks_xy(run_dir, messages, products_only)
    if tracks is None:
        return LATER
    pts = _map_points(run_dir)
    fig, ax = plt.subplots(figsize=(8, 7))
    drew = False
    if pts is not None and len(pts):
        grid, extent, cell = height_raster(pts)
        lo, hi = np.nanpercentile(grid, [2, 98])
        im = ax.imshow(grid, origin="lower", extent=extent, cmap="viridis", vmin=lo, vmax=hi,
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, label=f"highest point per {cell:.2g} m cell: height (m)",
                     shrink=0.8)
        drew = True
    for (label, xy), style in zip(tracks.items(), ("r-", "k--")):
        ax.plot(xy[:, 0], xy[:, 1], style, lw=1.2, label=label)
        drew = True
    if not drew:
        plt.close(fig)
        return None
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Map (top-down, coloured by height) and trajectory")
    ax.legend(loc="upper right", fontsize=8)  # "best" costs seconds on a big map
    return _fig_to_png(fig, out)


def _plot_gnss(series: dict[str, Any], out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    fix = series["fix"]
    odo = series["/odometry/georeferenced"]
    if not len(fix) and not len(odo):
        return None
    t0 = min([a[0, 0] for a in (fix, odo) if len(a)])
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    if len(fix):
        t = (fix[:, 0] - t0) * 1e-9
        good = fix[:, 1] >= 0
        axes[0].plot(t[good], fix[good, 4], "b.", ms=3, label="fix σ (horizontal)")
        axes[0].plot(t[~good], np.zeros((~good).sum()), "rx", ms=4, label="NO_FIX")
        axes[0].set_ylabel("GNSS σ (m)")
        # outages: gaps between good fixes longer than 3 periods
        tg = t[good]
        if len(tg) > 2:
            period = np.median(np.diff(tg))
            for a, b in zip(tg[:-1], tg[1:]):
                if b - a > 3 * period:
                    for ax in axes:
                        ax.axvspan(a, b, color="orange", alpha=0.3)
    if len(odo):
        axes[1].plot((odo[:, 0] - t0) * 1e-9, odo[:, 4], "g-", label="fused σ (horizontal)")
    axes[1].set_ylabel("trajectory σ (m)")
    axes[1].set_xlabel("time (s); orange: GNSS outages")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title("GNSS quality and outages along the track")
    return _fig_to_png(fig, out)


def _per_scan_quality(summary: dict[str, Any], run_dir: Path | None = None
                      ) -> dict[str, np.ndarray]:
    node = summary.get("nodes", {}).get("map_building", {}).get("summary", {}) or {}
    rows = node.get("per_scan") or []
    if not rows and run_dir is not None and (run_dir / "map_scans.json").exists():
        rows = json.loads((run_dir / "map_scans.json").read_text()).get("scans", [])
    out: dict[str, list] = {}
    for row in rows:
        for k, v in row.items():
            if isinstance(v, bool):
                continue
            if isinstance(v, (int, float)):
                out.setdefault(k, []).append(v)
            elif v is None:
                out.setdefault(k, []).append(np.nan)
    return {k: np.asarray(v, float) for k, v in out.items()}


def _plot_quality(summary: dict[str, Any], out: Path, run_dir: Path | None = None
                  ) -> Path | None:
    import matplotlib.pyplot as plt

    q = _per_scan_quality(summary, run_dir)
    keys = [k for k in ("fitness", "inlier_rmse_m", "q_a_m", "q_r_rad", "correction_m")
            if k in q and np.isfinite(q[k]).any()]
    if not keys:
        return None
    fig, axes = plt.subplots(len(keys), 1, figsize=(9, 1.8 * len(keys) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    x = np.arange(len(q[keys[0]]))
    for ax, k in zip(axes, keys):
        ax.plot(x, q[k], ".-", ms=2, lw=0.8)
        ax.set_ylabel(k)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("scan")
    axes[0].set_title("Per-scan registration quality (ICP fitness, RMSE, q_a, q_r)")
    return _fig_to_png(fig, out)


def _plot_tracks(run_dir: Path, out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    path = run_dir / "obstacles.json"
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    tracks = data.get("tracks") or {}
    if isinstance(tracks, list):
        tracks = {str(t.get("id", i)): t for i, t in enumerate(tracks)}
    frame_name = data.get("frame") or data.get("summary", {}).get("tracking_frame", "?")
    if not tracks:  # per-frame track states (obstacle_detection's obstacles.json)
        paths: dict[str, list] = {}
        for fr in data.get("frames", []):
            for t in fr.get("tracks", []):
                if t.get("confirmed", True) and "position" in t:
                    paths.setdefault(str(t["id"]), []).append(t["position"][:2])
        tracks = {tid: {"positions": pos} for tid, pos in paths.items()}
    fig, ax = plt.subplots(figsize=(8, 6))
    n = 0
    for tid, tr in tracks.items():
        pos = np.asarray(tr.get("positions") or tr.get("xy") or [], float)
        if pos.ndim == 2 and len(pos) > 1:
            ax.plot(pos[:, 0], pos[:, 1], "-", lw=1)
            ax.text(pos[-1, 0], pos[-1, 1], str(tid), fontsize=6)
            n += 1
    if n == 0:
        plt.close(fig)
        return None
    ax.set_aspect("equal")
    ax.set_title(f"Obstacle tracks ({n} confirmed tracks, frame {frame_name})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return _fig_to_png(fig, out)


def _plot_timing(summary: dict[str, Any], out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    labels, means, p95s = [], [], []
    for name, node in summary.get("nodes", {}).items():
        for topic, t in (node.get("timing") or {}).items():
            labels.append(f"{name}\n{topic}")
            means.append(t["mean_ms"])
            p95s.append(t["p95_ms"])
    if not labels:
        return None
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(labels) + 1.2))
    y = np.arange(len(labels))
    ax.barh(y - 0.2, means, 0.4, label="mean")
    ax.barh(y + 0.2, p95s, 0.4, label="p95")
    ax.set_yticks(y, labels, fontsize=7)
    ax.set_xlabel("callback time (ms)")
    ax.set_title("Per-stage timing")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3, axis="x")
    return _fig_to_png(fig, out)


def _img(path: Path | None, alt: str) -> str:
    if path is None:
        return f'<p class="missing">No data for: {html.escape(alt)}.</p>'
    b64 = base64.b64encode(path.read_bytes()).decode()
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">' \
           f'<figcaption>{html.escape(alt)} ({path.name})</figcaption></figure>'


def _table(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{html.escape(a)}</th><td>{html.escape(b)}</td></tr>"
                   for a, b in rows)
    return f"<table>{body}</table>"


#: the report's pictures: name -> (PNG file, caption), in the report's order
PICTURES: dict[str, tuple[str, str]] = {
    "map": ("report_map.png", "Map coloured by height, with trajectory"),
    "gnss": ("report_gnss.png", "GNSS quality and outages"),
    "quality": ("report_quality.png", "Registration quality per scan"),
    "tracks": ("report_tracks.png", "Obstacle tracks"),
    "timing": ("report_timing.png", "Per-stage timing"),
}


def _draw(name: str, run_dir: Path, args: tuple) -> Path | None | str:
    """Draw picture ``name`` into ``run_dir`` from its inputs ``args`` (see
    :func:`picture_inputs`); here or in a pictures process."""
    import matplotlib

    matplotlib.use("Agg")
    out = run_dir / PICTURES[name][0]
    if name == "map":
        return _plot_map(run_dir, out, *args)
    if name == "gnss":
        return _plot_gnss(load_run_series(run_dir, topics=_GNSS_TOPICS, messages=args[0]), out)
    if name == "quality":
        return _plot_quality(args[0], out, run_dir)
    if name == "tracks":
        return _plot_tracks(run_dir, out)
    return _plot_timing(args[0], out)


def picture_inputs(name: str, summary: dict[str, Any] | None = None,
                   messages: list[Any] | None = None, recorded: bool = True) -> tuple:
    """What picture ``name`` is drawn from, besides the run's product files: ``summary``
    (as in summary.json; quality: its ``nodes.map_building``, timing: every node's
    ``timing``); the recording's time series (the GNSS picture; the map's trajectories
    without trajectory products), decoded where the picture is drawn from ``messages``
    (the recording's messages of :data:`SERIES_TOPICS`, kept while recording; None: read
    from ``output.mcap``); ``recorded=False``: the recording is not written yet (an early
    map picture then returns :data:`LATER` if it needs it)."""

    def only(topics: tuple[str, ...]) -> list[Any] | None:
        return None if messages is None else [m for m in messages if m.topic in topics]

    if name == "map":
        return (only(_MAP_TOPICS) if recorded else None, not recorded)
    if name == "gnss":
        return (only(_GNSS_TOPICS),)
    if name in ("quality", "timing"):
        return (summary,)
    return ()


def _warm_up() -> None:
    """Import pyplot and draw a small figure (Agg, fonts): what the first picture of a
    process would otherwise wait for (~0.4 s)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1], label="σ")
    ax.legend()
    ax.set_title("warm-up")
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=50)
    plt.close(fig)


class Pictures:
    """The report's pictures drawn by forked processes (two by default), each picture
    as soon as its inputs exist: :meth:`draw` queues one (the first free process draws
    it), :func:`write_report` queues the rest and collects them all.

    ``process`` forks them during its set-up (before any thread of its own starts),
    warms them up (pyplot, fonts) once a CPU is free, draws the obstacle tracks when
    obstacle_detection's part has ended (or the node has finalized, in its own process),
    the map, quality and timing pictures as soon as every node has finalized and the GNSS
    one when the recording is closed: at the end only what was drawn last is waited for.
    A picture is the same PNG wherever it is drawn (tested).
    """

    def __init__(self, run_dir: str | Path, processes: int = 2) -> None:
        self.run_dir = Path(run_dir)
        self.processes = int(processes)
        self._pool = mp.get_context("fork").Pool(self.processes)
        self._queued: dict[str, Any] = {}
        self._warm = False
        self._lock = threading.Lock()  # queued from the main thread and from a merge thread

    def warm_up(self) -> None:
        """Have every process import pyplot and draw a small figure (once)."""
        with self._lock:
            if not self._warm:
                self._warm = True
                for _ in range(self.processes):  # each takes one: the other is busy
                    self._pool.apply_async(_warm_up)

    def draw(self, name: str, *args: Any) -> None:
        """Queue picture ``name`` with its inputs (:func:`picture_inputs`), unless it is
        queued already (and not yet collected by :meth:`result`)."""
        self.warm_up()
        with self._lock:
            if name not in self._queued:
                self._queued[name] = self._pool.apply_async(_draw, (name, self.run_dir, args))

    def result(self, name: str) -> Path | None | str:
        """Picture ``name``'s PNG (None: no data for it; :data:`LATER`: an early map
        that needs the recording); :data:`FAILED` if its process failed or it was
        never queued (the caller then draws it)."""
        pending = self._queued.pop(name, None)
        if pending is None:
            return FAILED
        try:
            return pending.get(timeout=600)
        except Exception as exc:  # noqa: BLE001 - drawn by the caller instead
            log.warning("report: the picture process failed on %s (%s); drawing here",
                        name, exc)
            return FAILED

    def close(self) -> None:
        """End the processes (what was queued and not collected is dropped)."""
        self._pool.terminate()
        self._pool.join()


def start_pictures(run_dir: str | Path, jobs: int | None = None) -> Pictures | None:
    """Fork the pictures' processes (None: one CPU, or no fork on this platform:
    :func:`write_report` draws the pictures itself)."""
    jobs = min(2, os.cpu_count() or 1) if jobs is None else int(jobs)
    if jobs > 1 and "fork" in mp.get_all_start_methods():
        return Pictures(Path(run_dir), processes=min(jobs, 2))
    return None


def write_report(run_dir: str | Path, jobs: int | None = None,
                 pictures: Pictures | None = None,
                 series_messages: list[Any] | None = None) -> Path:
    """Write ``report.html`` and ``report_*.png`` into ``run_dir``; returns the HTML path.

    ``jobs``: processes for the pictures (default: 2 when the machine has 2 CPUs), see
    :class:`Pictures`; ``pictures``: processes already started (:func:`start_pictures`),
    maybe with pictures already queued, which this ends; the PNGs are the same either
    way (tested). ``series_messages``: the recording's messages of :data:`SERIES_TOPICS`,
    if the caller kept them (see :func:`load_run_series`).
    """
    run_dir = Path(run_dir)
    if pictures is None:
        pictures = start_pictures(run_dir, jobs)
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        if pictures is not None:  # the longest first
            for name in ("map", "quality", "timing", "gnss", "tracks"):
                pictures.draw(name, *picture_inputs(name, summary, series_messages))
        drawn: dict[str, Path | None] = {}
        for name in PICTURES:
            png = pictures.result(name) if pictures is not None else FAILED
            if png == LATER:  # an early map without trajectory products: now with series
                pictures.draw(name, *picture_inputs(name, summary, series_messages))
                png = pictures.result(name)
            if png in (FAILED, LATER):
                png = _draw(name, run_dir, picture_inputs(name, summary, series_messages))
            drawn[name] = png
    finally:
        if pictures is not None:
            pictures.close()
    pics = [(caption, drawn[name]) for name, (_, caption) in PICTURES.items()]
    rep = summary.get("replay", {})
    overview = [
        ("bag", summary.get("bag", "")),
        ("software", f"{summary['software']['name']} {summary['software']['version']}"),
        ("bag duration", f"{rep.get('bag_duration_s', 0):.1f} s"),
        ("processing", f"{rep.get('total_wall_s', 0):.1f} s wall, "
                       f"{rep.get('speed_x_realtime') or 0:.1f}x real time (replay)"),
        ("inputs", ", ".join(f"{g} <- {b}" for g, b in summary["topics"]["inputs"].items())),
        ("missing inputs", ", ".join(summary["skipped"]["missing_inputs"]) or "none"),
    ]
    acct = []
    for name, node in summary.get("nodes", {}).items():
        for topic, c in node.get("inputs", {}).items():
            reasons = ", ".join(f"{r}: {n}" for r, n in c["rejected_by_reason"].items())
            acct.append((f"{name} {topic}", f"received {c['received']}, used {c['used']}, "
                         f"rejected {c['rejected']}" + (f" ({reasons})" if reasons else "")
                         + (f", pending {c['pending']}" if c["pending"] else "")))
    metrics_html = ""
    mpath = run_dir / "metrics.json"
    if mpath.exists():
        m = json.loads(mpath.read_text()).get("metrics", {})
        metrics_html = "<h2>Metrics against truth</h2>" + _table(
            [(k, f"{v:.4g}" if isinstance(v, float) else str(v)) for k, v in sorted(m.items())])
    products = []
    for name, files in summary.get("products", {}).items():
        for k, v in (files or {}).items():
            products.append((f"{name}: {k}", str(v)))
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>lidar_registration report: {html.escape(Path(summary.get('bag', '')).name)}</title>
<style>
body {{ font-family: sans-serif; max-width: 1000px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #ccc; padding: 3px 8px; text-align: left; font-size: 13px; }}
th {{ background: #f3f3f3; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
.missing {{ color: #a00; }}
</style></head><body>
<h1>Processing report</h1>
{_table(overview)}
{metrics_html}
<h2>Pictures</h2>
{''.join(_img(p, alt) for alt, p in pics)}
<h2>Input accounting</h2>
{_table(acct)}
<h2>Products</h2>
{_table(products)}
</body></html>
"""
    out = run_dir / "report.html"
    out.write_text(doc)
    return out


if __name__ == "__main__":  # pragma: no cover - convenience
    import sys

    print(write_report(sys.argv[1]))
