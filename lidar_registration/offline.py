"""Offline processing: run the node graph over a bag through the replay backend.

``process_bag`` discovers the input topics by message type, builds every
available node on one :class:`~lidar_registration.runtime.replay.ReplayContext`,
replays the bag (deterministic, as fast as the CPU allows), records every input
and output topic to ``output.mcap``, lets each node write its products
(``Node.finalize``), and writes ``summary.json`` and the effective parameters
(``params_effective.yaml``: rerunning with it reproduces the results).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pickle
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lidar_registration import __version__

__all__ = ["INPUT_TYPES", "TopicPlan", "discover_topics", "process_bag", "ProgressBar"]

log = logging.getLogger(__name__)

#: graph input name -> (message type, required?)
INPUT_TYPES: dict[str, tuple[str, bool]] = {
    "/points": ("sensor_msgs/msg/PointCloud2", True),
    "/imu/data": ("sensor_msgs/msg/Imu", False),
    "/gnss/fix": ("sensor_msgs/msg/NavSatFix", False),
    "/gnss/vel": ("geometry_msgs/msg/TwistWithCovarianceStamped", False),
    "/odom": ("nav_msgs/msg/Odometry", False),
    "/tf_static": ("tf2_msgs/msg/TFMessage", False),
    "/tf": ("tf2_msgs/msg/TFMessage", False),
}

#: topics our own nodes publish: a bag that already holds them (e.g. a bag recorded from a
#: previous run) is not fed back into the graph under these names
#: what ``process`` changes from the nodes' live defaults (a params file or -p wins):
#: offline, the georeference node smooths the whole trajectory (RTS) before georeferencing
#: and map_building also builds the compact planar map (planes.json, map/planes)
PROCESS_DEFAULTS: dict[str, dict[str, Any]] = {
    "georeference": {"offline_smoothing": True},
    # the planar map's EM in a worker process beside the registration (the same planes)
    "map_building": {"planes.enabled": True, "planes_worker": (os.cpu_count() or 1) > 1},
}

#: recorded 1 in n by default (``record_all`` keeps all): the fused cloud is K times the
#: input, and its ground points (a large part of it) follow it, so that the recorded ground
#: clouds are those of the recorded fused clouds; the obstacle points (small) stay complete.
#: The deskewed clouds (sensor frame, an intermediate: every point of every scan is in the
#: recorded input and, motion-compensated point by point, in points/georeferenced) as the
#: same frames: as large as the input, they cost a forked part's recording and its merge
#: into output.mcap ~1 GB each on a 30 s HDL-64 drive (2.5 s of the run, measured)
RECORD_EVERY_DEFAULT = {"/points/deskewed": 10, "/points/fused": 10, "/points/ground": 10}
#: a forked part's recording is a temporary the parent merges into output.mcap (which it
#: compresses if asked to): written uncompressed, the data are compressed once at most
PART_COMPRESSION = "none"
#: the forked part's tag: its recording is ``.<tag>.mcap`` and its result ``.<tag>.pkl``
PART_TAG = "part1"

OUTPUT_TOPICS = {
    "/points/georeferenced", "/points/deskewed", "/points/fused", "/points/ground",
    "/points/obstacles", "/odometry/georeferenced", "/odometry/mapped", "/map", "/map/path",
    "/map/planes", "/obstacles/markers", "/obstacles/grid", "/diagnostics",
}


@dataclass
class TopicPlan:
    """Which bag topic feeds which graph input; what was skipped and why."""

    remap: dict[str, str] = field(default_factory=dict)  # bag topic -> graph topic
    missing: list[str] = field(default_factory=list)  # graph inputs with no bag topic
    ignored: dict[str, str] = field(default_factory=dict)  # bag topic -> reason

    def as_dict(self) -> dict[str, Any]:
        return {"inputs": {g: b for b, g in self.remap.items()}, "missing": self.missing,
                "ignored": self.ignored}


def discover_topics(reader: Any, explicit: dict[str, str] | None = None) -> TopicPlan:
    """Map bag topics to graph inputs: explicit ``{graph_input: bag_topic}`` first, then by
    message type (an exact name match wins, else the busiest topic of that type)."""
    explicit = {("/" + k.lstrip("/")): v for k, v in (explicit or {}).items()}
    topics = reader.topics()
    plan = TopicPlan()
    taken: set[str] = set()
    for graph, (typename, _required) in INPUT_TYPES.items():
        bag_topic = explicit.get(graph)
        if bag_topic is not None:
            if bag_topic not in topics:
                raise ValueError(f"--topics: {bag_topic!r} is not in the bag")
        else:
            candidates = [t for t in reader.topics_of_type(typename)
                          if t not in taken and t not in OUTPUT_TOPICS]
            if graph in ("/tf", "/tf_static"):
                candidates = [t for t in candidates if t == graph]
            if graph in candidates:
                bag_topic = graph
            elif candidates:
                bag_topic = candidates[0]
        if bag_topic is None:
            if graph != "/tf":  # /tf is only an input when a robot publishes it
                plan.missing.append(graph)
            continue
        plan.remap[bag_topic] = graph
        taken.add(bag_topic)
    for name, info in topics.items():
        if name not in plan.remap:
            plan.ignored[name] = (f"not an input of the graph ({info.typename})"
                                  if name not in OUTPUT_TOPICS else
                                  "a topic the graph itself publishes")
    return plan


class ProgressBar:
    """Scans done, rate, ETA on stderr (a line per second when not a terminal)."""

    def __init__(self, total: int, enabled: bool = True, stream: Any = None) -> None:
        self.total = max(total, 1)
        self.done = 0
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def step(self, n: int = 1) -> None:
        self.done += n
        now = time.perf_counter()
        if self.enabled and (now - self._last > (0.2 if self._tty else 2.0)
                             or self.done >= self.total):
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        elapsed = now - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        frac = min(self.done / self.total, 1.0)
        bar = "#" * int(frac * 30)
        text = (f"[{bar:<30}] {self.done}/{self.total} scans  {rate:6.1f} scans/s  "
                f"ETA {eta:5.1f} s")
        if self._tty:
            self.stream.write("\r" + text)
            if self.done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _node_overrides(params_file: str | Path | None, name: str
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(shared /** parameters, the node's own)`` from a params file."""
    from lidar_registration.params import load_params_sections

    if params_file is None:
        return {}, {}
    return load_params_sections(params_file, name)


def _calibration_params(cls: type, calibration: dict[str, Any] | None) -> dict[str, Any]:
    """The calibration keys node class ``cls`` declares (``calibration.k`` or ``k``)."""
    if not calibration:
        return {}
    from lidar_registration.params import config_fields

    names = {n for n, _, _ in config_fields(cls.CONFIG_CLASS)}
    out = {}
    for key, value in calibration.items():
        for name in (f"calibration.{key}", key):
            if name in names:
                out[name] = value
                break
    return out


def _live_tf(node: Any) -> bool:
    """Does ``node`` broadcast /tf while the bag plays? The georeference node in offline
    mode (``offline_smoothing``) publishes its smoothed TF in finalize only, after every
    other node has seen its last cloud, so its /tf ties no one to it during the replay."""
    return not getattr(getattr(node, "_config", None), "offline_smoothing", False)


def graph_components(ctx: Any, built: dict[str, Any]) -> list[list[str]]:
    """The nodes of ``ctx`` grouped into independent parts: two nodes are in one part when
    one publishes a topic the other subscribes to (/tf from a node that broadcasts it
    during the replay included; /diagnostics is nobody's input). Parts keep the order of
    ``built``; the part holding the first node comes first."""
    key = {node.get_name(): k for k, node in built.items()}
    pubs, subs = ({t: {key[n] for n in names if n in key} for t, names in g.items()}
                  for g in ctx.graph())
    parent = {n: n for n in built}

    def find(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for topic, writers in pubs.items():  # names in both maps are keys of ``built``
        if topic in ("/tf", "/tf_static"):
            writers = {w for w in writers if _live_tf(built[w])}
        for w in writers:
            for r in subs.get(topic, set()):
                if w != r:
                    parent[find(w)] = find(r)
    parts: dict[str, list[str]] = {}
    for n in built:
        parts.setdefault(find(n), []).append(n)
    return list(parts.values())


@dataclass
class _Setup:
    """What every part of the graph needs to build its nodes the same way."""

    params_file: str | Path | None
    auto: dict[str, Any]
    remaps: dict[str, dict[str, str]]
    calibration: dict[str, Any] | None
    overrides: dict[str, dict[str, Any]] | None


def _build_nodes(names: list[str], ctx: Any, setup: _Setup
                 ) -> tuple[dict[str, Any], dict[str, str]]:
    from lidar_registration.nodes import node_class

    built: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    for name in names:
        try:
            cls = node_class(name)
        except ImportError as exc:
            skipped[name] = f"not available: {exc}"
            log.warning("node %s not available: %s", name, exc)
            continue
        shared, own = _node_overrides(setup.params_file, name)
        params = dict(PROCESS_DEFAULTS.get(name, {}))
        params.update(setup.auto.get(name, {}))
        params.update(own)
        params.update(_calibration_params(cls, setup.calibration))
        params.update((setup.overrides or {}).get(name, {}))
        params["use_sim_time"] = True
        params.pop("output_dir", None)  # products go to out_dir, through finalize()
        built[name] = cls(context=ctx, parameter_overrides=params, shared_overrides=shared,
                          remappings=setup.remaps.get(name))
    return built, skipped


def _run_part(built: dict[str, Any], ctx: Any, bag: str | Path, plan: TopicPlan,
              out_dir: Path, progress: Callable[[Any], None] | None = None,
              on_finalized: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Replay the bag through one part of the graph, finalize its nodes (then
    ``on_finalized(name)``: its products are written); a picklable result (what
    summary.json needs of these nodes)."""
    from lidar_registration.io.bags import BagReader

    t_replay = time.perf_counter()
    stats = ctx.play(BagReader(bag).messages(topics=list(plan.remap)), remap=plan.remap,
                     progress=progress)
    replay_s = time.perf_counter() - t_replay
    # let the last timers (diagnostics, throttled publications) run once more
    if stats.end_ns is not None:
        ctx.spin_until(stats.end_ns + 1_000_000_000)
    products: dict[str, dict[str, str]] = {}
    node_summaries: dict[str, Any] = {}
    for name, node in built.items():
        t0 = time.perf_counter()
        try:
            products[name] = node.finalize(out_dir) or {}
        except Exception as exc:  # one node's failure must not lose the others' products
            log.error("finalize of %s failed: %s\n%s", name, exc, traceback.format_exc())
            products[name] = {"error": f"finalize failed: {exc}"}
        try:
            node_summary = node.summary()
        except Exception as exc:
            node_summary = {"error": f"summary failed: {exc}"}
        node_summaries[name] = _jsonable({
            "inputs": node.inputs.as_dict(),
            "accounting_balanced": node.inputs.balanced(),
            "timing": node.timing_summary(),
            "finalize_s": time.perf_counter() - t0,
            "diagnostics": node.diagnostics.as_dict(),
            "summary": node_summary,
        })
        if on_finalized is not None:
            try:
                on_finalized(name)
            except Exception as exc:  # noqa: BLE001 - the report is a view
                log.warning("after the finalize of %s: %s", name, exc)
    # a last /diagnostics after finalize, so what was settled there is on the record too
    for node in built.values():
        try:
            node.publish_diagnostics()
        except Exception as exc:  # noqa: BLE001 - diagnostics must not lose the products
            log.error("final diagnostics of %s failed: %s", node.get_name(), exc)
    result = {"stats": dataclasses.asdict(stats), "replay_s": replay_s, "products": products,
              "nodes": node_summaries, "record_skipped": dict(ctx.record_skipped),
              "configs": {name: node._config for name, node in built.items()
                          if getattr(node, "_config", None) is not None},
              "effective_parameters": {name: _jsonable(node.effective_parameters())
                                       for name, node in built.items()}}
    # the part is done: its nodes release what they hold (a planar-map worker process)
    for node in built.values():
        try:
            node.destroy_node()
        except Exception as exc:  # noqa: BLE001 - the results are taken already
            log.warning("destroying %s failed: %s", node.get_name(), exc)
    return result


def _run_recorded_part(names: list[str], setup: _Setup, bag: str | Path, plan: TopicPlan,
                       out_dir: Path, record_topics: set[str], record_every: dict[str, int],
                       compression: str, tag: str) -> dict[str, Any]:
    """Run ``names`` on a replay context of their own recording their outputs to
    ``out_dir/.<tag>.mcap`` (in the forked child, or here if the child failed)."""
    from lidar_registration.runtime.replay import ReplayContext

    ctx = ReplayContext(record_path=out_dir / f".{tag}.mcap", record_every=record_every,
                        record_topics=record_topics, record_compression=compression,
                        record_scratch=True)
    built, _ = _build_nodes(names, ctx, setup)
    result = _run_part(built, ctx, bag, plan, out_dir)
    ctx.close()
    return result


def _merge_recording(part: Path, ctx: Any) -> None:
    """Copy a part's recording into ``ctx``'s, then delete it: its chunks spliced in as
    they are (``ReplayContext.splice_recording``), else message by message, read front
    to back (a replay recording is written in log-time order, so the file order is the
    time order without the indexed reader's merge by time: 0.6 vs 0.9 s for 430 MB)."""
    from lidar_registration.io.bags import read_mcap_stream

    if not ctx.splice_recording(part):
        for bm in read_mcap_stream(part):
            ctx.record_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
    part.unlink(missing_ok=True)


def _part_in_child(names: list[str], setup: _Setup, bag: str | Path, plan: TopicPlan,
                   out_dir: Path, record_topics: set[str], record_every: dict[str, int],
                   compression: str, tag: str) -> int:
    """Fork: run ``names`` in a child process recording to ``out_dir/.<tag>.mcap`` and
    leaving its result in ``out_dir/.<tag>.pkl``. Returns the child's pid."""
    sys.stdout.flush()
    sys.stderr.flush()
    parent_pid = os.getpid()
    pid = os.fork()
    if pid:
        return pid
    code = 1
    try:
        _die_with_parent(parent_pid)
        result = _run_recorded_part(names, setup, bag, plan, out_dir, record_topics,
                                    record_every, compression, tag)
        tmp = out_dir / f".{tag}.pkl.tmp"
        tmp.write_bytes(pickle.dumps(result))
        os.replace(tmp, out_dir / f".{tag}.pkl")
        code = 0
    except BaseException:  # noqa: BLE001 - the parent reruns the part in-process
        traceback.print_exc()
    finally:
        os._exit(code)


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when its parent dies (a killed ``process`` leaves no
    orphan part running)."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _child_result(pid: int, status: int, out_dir: Path, tag: str) -> dict[str, Any] | None:
    """A part's child has ended with ``status`` (``os.waitpid``): its result, or None if it
    failed (its leftovers are removed: the part is then rerun here)."""
    pkl, part = out_dir / f".{tag}.pkl", out_dir / f".{tag}.mcap"
    result = None
    if os.waitstatus_to_exitcode(status) == 0 and pkl.exists():
        result = pickle.loads(pkl.read_bytes())
    else:
        log.error("the part of the graph in process %d failed (status %s): running it here",
                  pid, status)
        part.unlink(missing_ok=True)
    pkl.unlink(missing_ok=True)
    return result


class _ChildMerge(threading.Thread):
    """Wait for a part's child in a thread of this process and copy its recording into
    ``ctx`` as soon as it has ended, while this process still runs its own part (the
    child's part usually ends first; copying its messages then costs this part little:
    the compression and the file writes of the recording's writer thread release the
    GIL). A failed child leaves ``result`` None (the part is then rerun here)."""

    def __init__(self, pid: int, out_dir: Path, tag: str, ctx: Any,
                 on_ended: Callable[[], None] | None = None) -> None:
        super().__init__(name=f"merge:{tag}", daemon=True)
        self.pid, self.out_dir, self.tag, self.ctx = pid, out_dir, tag, ctx
        self.on_ended = on_ended  # called here once the child has ended well
        self.result: dict[str, Any] | None = None
        self.merge_s = 0.0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            _, status = os.waitpid(self.pid, 0)
            self.result = _child_result(self.pid, status, self.out_dir, self.tag)
            if self.result is not None:
                if self.on_ended is not None:
                    try:
                        self.on_ended()
                    except Exception as exc:  # noqa: BLE001 - the report is a view
                        log.warning("after the part in process %d: %s", self.pid, exc)
                t0 = time.perf_counter()
                _merge_recording(self.out_dir / f".{self.tag}.mcap", self.ctx)
                self.merge_s = time.perf_counter() - t0
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            self.error = exc


#: open3d's module that imports plotly and dash (see :func:`_import_open3d_lightly`)
_O3D_PLOTLY = "open3d.visualization.draw_plotly"
#: filterpy's statistics module: imports scipy.stats (see :func:`_import_filterpy_lightly`)
_FILTERPY_STATS = "filterpy.stats"


#: glibc malloc for a batch run (see :func:`keep_freed_memory`): arrays up to 64 MB come
#: from the heap, which keeps up to 256 MB freed at its top (and grows by 64 MB at once)
_MALLOPT = {-3: 64 << 20, -1: 256 << 20, -2: 64 << 20}  # M_MMAP_THRESHOLD, M_TRIM_, M_TOP_PAD


#: a previous run's files in the output directory that a new run rewrites, large ones first
#: (see :func:`_set_aside_old_outputs`)
_REWRITTEN = ("output.mcap", f".{PART_TAG}.mcap", "map.las", "map.ply", "map.pcd")
#: the folder they are moved to (one per run; ``.old-<pid>``)
_OLD_PREFIX = ".old-"


def _check_not_an_output(bag: str | Path, out_dir: Path) -> None:
    """ValueError if ``bag`` is (or holds) a file this run writes in ``out_dir``: the bag
    would be overwritten while it is read (``process run/output.mcap --out run``)."""
    bag_path, out = Path(bag).resolve(), out_dir.resolve()
    if bag_path == out or bag_path in {(out / n).resolve() for n in _REWRITTEN}:
        raise ValueError(f"the bag {bag} is in the output directory {out_dir} as a file "
                         "this run writes: choose another --out")


def _set_aside_old_outputs(out_dir: Path) -> list[Path]:
    """Move a previous run's large files in ``out_dir`` into a hidden folder (a rename,
    O(1)) and return the folders to delete, this one and any a killed run left.

    Opening an existing file for writing truncates it, and freeing the extents of a
    2.7 GB ``output.mcap`` took 1.76 s (ext4 with discard) on the run's critical path;
    :func:`_delete_in_background` frees them beside the run instead."""
    old = [p for p in (out_dir / n for n in _REWRITTEN) if p.is_file()]
    folders = [p for p in out_dir.glob(_OLD_PREFIX + "*") if p.is_dir()]
    if old:
        here = out_dir / f"{_OLD_PREFIX}{os.getpid()}"
        try:
            here.mkdir(exist_ok=True)
            for p in old:
                os.replace(p, here / p.name)
        except OSError as exc:  # (then the files are truncated when rewritten, as before)
            log.warning("could not move the previous run's files aside: %s", exc)
        if here not in folders:
            folders.append(here)
    return folders


def _delete_in_background(folders: list[Path]) -> threading.Thread | None:
    """Delete ``folders`` in a daemon thread (None: nothing to delete); join it to wait."""
    if not folders:
        return None
    import shutil

    def run() -> None:
        for f in folders:
            shutil.rmtree(f, ignore_errors=True)

    thread = threading.Thread(target=run, name="delete-old-outputs", daemon=True)
    thread.start()
    return thread


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for reuse in this process (and the processes
    it forks) instead of returning it to the kernel: ``process`` allocates and frees
    clouds of 1-10 MB at every scan, which by default are mapped and unmapped each time,
    every page faulted in and zeroed again (~140-220k page faults per part of the graph on
    the 30 s vlp16 drive, 0.3-0.5 s of system CPU; ~60k with this, peak memory the same).
    Returns False where there is no glibc ``mallopt`` (nothing is changed then)."""
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("c")
        mallopt = getattr(ctypes.CDLL(name), "mallopt", None) if name else None
        if mallopt is None:
            return False
        return all(mallopt(param, value) == 1 for param, value in _MALLOPT.items())
    except (OSError, AttributeError, TypeError) as exc:
        log.debug("mallopt: %s", exc)
        return False


def _import_lightly(package: str, heavy: str) -> None:
    """Import ``package`` with its submodule ``heavy`` as a stand-in whose functions import
    the real module when first called (then it is left to the normal import). Nothing is
    done if either is imported already; ``package`` is imported as usual if this fails.
    Only for a ``heavy`` module of which ``package`` imports functions, never constants."""
    if package in sys.modules or heavy in sys.modules:
        return
    import importlib
    import types

    stub = types.ModuleType(heavy)

    def stand_in(attr: str) -> Callable[..., Any]:
        if attr.startswith("__"):
            raise AttributeError(attr)

        def call(*args: Any, **kwargs: Any) -> Any:
            if sys.modules.get(heavy) is stub:
                del sys.modules[heavy]
            return getattr(importlib.import_module(heavy), attr)(*args, **kwargs)

        call.__name__ = call.__qualname__ = attr
        return call

    stub.__getattr__ = stand_in  # type: ignore[method-assign]
    sys.modules[heavy] = stub
    try:
        importlib.import_module(package)
    except Exception as exc:  # noqa: BLE001 - the normal import then says what is wrong
        log.debug("%s without %s: %s", package, heavy, exc)
        for name in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
            del sys.modules[name]
    finally:
        if sys.modules.get(heavy) is stub:
            del sys.modules[heavy]


def _import_open3d_lightly() -> None:
    """Import open3d without its ``visualization.draw_plotly`` module, whose imports of
    plotly and dash (for a browser viewer nothing here uses) are ~0.3 s of ``process``'s
    start (see :func:`_import_lightly`)."""
    _import_lightly("open3d", _O3D_PLOTLY)


def _import_filterpy_lightly() -> None:
    """Import filterpy without its ``stats`` module, whose import of scipy.stats (its
    distributions' docstrings are built at import) is ~0.8 s of ``process``'s start: the
    Kalman filters import only ``logpdf`` from it, for their likelihood, which nothing
    here reads (see :func:`_import_lightly`)."""
    _import_lightly("filterpy", _FILTERPY_STATS)


def process_bag(bag: str | Path, out_dir: str | Path, params_file: str | Path | None = None,
                topics: dict[str, str] | None = None, nodes: list[str] | None = None,
                overrides: dict[str, dict[str, Any]] | None = None,
                progress: bool = True, report: bool = True,
                calibration: dict[str, Any] | None = None,
                record_all: bool = False, compression: str = "none",
                jobs: int | None = None) -> dict[str, Any]:
    """Run the graph over ``bag`` into ``out_dir``; returns the summary dict.

    ``calibration`` (the calibration YAML as a dict) goes to every node whose schema has
    the key, as ``calibration.<key>`` or ``<key>``; explicit ``overrides`` win.
    ``jobs``: processes (default: up to 2, as CPUs allow). The graph splits into parts
    that share no topic (by default georeference -> map_building, and motion_correction
    -> temporal_fusion -> obstacle_detection); with ``jobs >= 2`` the second part runs in
    a forked process on its own replay of the bag and its recording is merged into
    output.mcap. Each part is deterministic on its own, so the outputs are the same as
    with ``jobs=1`` (tested).
    """
    from lidar_registration.io.bags import BagReader
    from lidar_registration.nodes import NODE_MODULES
    from lidar_registration.params import dump_yaml
    from lidar_registration.runtime.replay import ReplayContext

    wall0 = time.perf_counter()
    _import_open3d_lightly()
    _import_filterpy_lightly()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_not_an_output(bag, out_dir)
    old_outputs = _set_aside_old_outputs(out_dir)  # deleted once the forks are made
    reader = BagReader(bag, exact_spans=False)  # names, types and counts: the summary's
    plan = discover_topics(reader, topics)
    if "/points" in plan.missing:
        log.warning("%s: no sensor_msgs/msg/PointCloud2 topic: only the trajectory is "
                    "computed", bag)
    wanted = list(nodes or NODE_MODULES)
    unknown = [n for n in wanted if n not in NODE_MODULES]
    if unknown:
        raise ValueError(f"unknown node(s) {unknown}; known: {list(NODE_MODULES)}")
    jobs = max(1, min(2, os.cpu_count() or 1) if jobs is None else int(jobs))

    record_every = {} if record_all else dict(RECORD_EVERY_DEFAULT)
    # no GNSS in the bag: map_building becomes pure LiDAR odometry on the deskewed clouds
    lidar_only = "/gnss/fix" in plan.missing
    auto: dict[str, Any] = {}
    remaps: dict[str, dict[str, str]] = {}
    if lidar_only and "map_building" in wanted:
        source = "/points/deskewed" if "motion_correction" in wanted else "/points"
        auto["map_building"] = {"input_mode": "sensor"}
        remaps["map_building"] = {"points/georeferenced": source}
        log.warning("no GNSS in the bag: map_building runs as LiDAR odometry on %s", source)
    setup = _Setup(params_file, auto, remaps, calibration, overrides)

    # the graph's parts: from the nodes built once on a context that records nothing
    probe = ReplayContext()
    probe_built, skipped_nodes = _build_nodes(wanted, probe, setup)
    parts = graph_components(probe, probe_built) if jobs > 1 else [list(probe_built)]
    pubs, _ = probe.graph()
    # offline the map's prior is the smoothed trajectory, already as good as it gets:
    # map_building's wait for the online INS to align (start_max_wait_s) would only drop
    # the first scans (a short drive without GNSS velocity would get no map at all)
    geo = probe_built.get("georeference")
    if geo is not None and getattr(geo._config, "offline_smoothing", False) \
            and "map_building" in probe_built \
            and "start_max_wait_s" not in _node_overrides(params_file, "map_building")[1] \
            and "start_max_wait_s" not in (overrides or {}).get("map_building", {}):
        auto.setdefault("map_building", {})["start_max_wait_s"] = 0.0
    for node in probe_built.values():
        node.destroy_node()
    del probe, probe_built
    here = parts[0]
    elsewhere = [n for part in parts[1:] for n in part]

    child = None
    processes = 1
    if elsewhere:
        record_topics = {t for t, w in pubs.items() if w & set(elsewhere)}
        child = _part_in_child(elsewhere, setup, bag, plan, out_dir, record_topics,
                               record_every, PART_COMPRESSION, PART_TAG)
    from lidar_registration.report import SERIES_TOPICS, picture_inputs, start_pictures

    # the report's pictures are drawn by processes forked now, before this process starts
    # a thread; they wait for a free CPU and for their inputs (see report.Pictures)
    pictures = start_pictures(out_dir) if report else None
    deleting = _delete_in_background(old_outputs)  # (after the part's and pictures' forks)
    try:
        # the report's time series are kept while recording (not read back from output.mcap)
        ctx = ReplayContext(record_path=out_dir / "output.mcap", record_every=record_every,
                            record_compression=compression, record_tap=SERIES_TOPICS)
        merger = None
        if child is not None:
            on_ended = None
            if pictures is not None:
                def on_ended() -> None:
                    # the other CPU is free: the pictures' processes get ready, and the
                    # obstacle tracks (that part's product) are drawn now
                    pictures.warm_up()
                    if "obstacle_detection" in elsewhere:
                        pictures.draw("tracks", *picture_inputs("tracks"))
            merger = _ChildMerge(child, out_dir, PART_TAG, ctx, on_ended)
            merger.start()
        elif pictures is not None:
            pictures.warm_up()  # one part: the other CPU is free from the start
        built, _ = _build_nodes(here, ctx, setup)
        phases = {"setup_s": time.perf_counter() - wall0}

        points_topic = next((b for b, g in plan.remap.items() if g == "/points"), None)
        n_scans = reader.topics()[points_topic].count if points_topic else 0
        bar = ProgressBar(n_scans, enabled=progress)

        def on_message(bm: Any) -> None:
            if bm.topic == points_topic:
                bar.step()

        def on_finalized(name: str) -> None:
            if pictures is not None and name == "obstacle_detection":  # in this part
                pictures.draw("tracks", *picture_inputs("tracks"))  # (obstacles.json)

        t_parts = time.perf_counter()
        results = [_run_part(built, ctx, bag, plan, out_dir, on_message, on_finalized)]
        phases["part_here_s"] = time.perf_counter() - t_parts
        if merger is not None:
            t_wait = time.perf_counter()
            merger.join()
            # the rest of the merge after this part ended, and all of it
            phases["wait_for_child_s"] = time.perf_counter() - t_wait
            phases["merge_recording_s"] = merger.merge_s
            if merger.error is not None:
                raise merger.error
            other = merger.result
            processes = 2 if other is not None else 1
            if other is None:  # the child failed: the same part, here, after ours
                other = _run_recorded_part(elsewhere, setup, bag, plan, out_dir,
                                           record_topics, record_every, PART_COMPRESSION,
                                           PART_TAG)
                t_merge = time.perf_counter()
                _merge_recording(out_dir / f".{PART_TAG}.mcap", ctx)
                phases["merge_recording_s"] = time.perf_counter() - t_merge
            results.append(other)

        order = {n: i for i, n in enumerate(wanted)}

        def merged(key: str) -> dict[str, Any]:
            out = {k: v for r in results for k, v in r[key].items()}
            return dict(sorted(out.items(), key=lambda kv: order.get(kv[0], len(order))))

        node_summaries, products = merged("nodes"), merged("products")
        if pictures is not None:
            # every node has finalized: every product file exists, and what the quality
            # and timing pictures read of summary.json is known (as written there); the
            # GNSS picture waits for the recording's series (write_report)
            nodes_json = {"nodes": json.loads(json.dumps(_jsonable(node_summaries)))}
            for name in ("map", "quality", "timing", "tracks"):
                pictures.draw(name, *picture_inputs(name, nodes_json, recorded=False))
        t_close = time.perf_counter()
        ctx.close()
        phases["close_recording_s"] = time.perf_counter() - t_close

        configs, effective = merged("configs"), merged("effective_parameters")
        stats = results[0]["stats"]  # the part here played every message of the bag
        replay_s = max(r["replay_s"] for r in results)
        record_skipped = {t: n for r in results for t, n in r["record_skipped"].items()}
        (out_dir / "params_effective.yaml").write_text(dump_yaml(configs))
        span = (stats["start_ns"], stats["end_ns"])
        bag_duration_s = (span[1] - span[0]) * 1e-9 if span[0] is not None else 0.0
        wall_s = time.perf_counter() - wall0
        summary = {
            "software": {"name": "lidar_registration", "version": __version__},
            "bag": str(bag),
            "output_dir": str(out_dir),
            "topics": plan.as_dict(),
            "modes": {"lidar_only": lidar_only, "automatic": auto,
                      "remappings": remaps},
            "skipped": {"missing_inputs": plan.missing, "nodes": skipped_nodes,
                        "ignored_topics": plan.ignored},
            "replay": {"recorded_one_in": record_every, "compression": compression,
                       "not_recorded": record_skipped, "processes": processes,
                       "parts": [here] + ([elsewhere] if elsewhere else []),
                       "bag_messages": stats["bag_messages"],
                       "delivered": sum(r["stats"]["delivered"] for r in results),
                       "published": sum(r["stats"]["published"] for r in results),
                       "timers_fired": sum(r["stats"]["timers_fired"] for r in results),
                       "by_topic": stats["by_topic"], "bag_duration_s": bag_duration_s,
                       "replay_wall_s": replay_s, "total_wall_s": wall_s,
                       "phases_s": phases,
                       "speed_x_realtime": bag_duration_s / replay_s if replay_s > 0
                       else None},
            "nodes": node_summaries,
            "products": products,
            "effective_config": "params_effective.yaml",
            "effective_parameters": effective,
        }
        (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
        if deleting is not None:
            deleting.join()  # (long done: it ran beside the whole run)
        if report:
            try:
                from lidar_registration.report import write_report

                t_report = time.perf_counter()
                summary["products"]["report"] = {
                    "report": write_report(out_dir, pictures=pictures,
                                           series_messages=ctx.recorded_tap).name}
                phases["report_s"] = time.perf_counter() - t_report
                summary["replay"]["total_wall_s"] = time.perf_counter() - wall0
                (out_dir / "summary.json").write_text(json.dumps(_jsonable(summary),
                                                                 indent=2))
            except Exception as exc:  # the report is a view: its failure keeps the results
                log.error("report failed: %s\n%s", exc, traceback.format_exc())
        return summary
    except BaseException:
        if pictures is not None:
            pictures.close()  # (write_report ends them otherwise)
        raise


def _jsonable(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj
