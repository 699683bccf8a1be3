"""Cyclone DDS backend: the nodes on the ROS 2 wire, without rclpy.

Speaks what ``rmw_cyclonedds_cpp`` (Jazzy) speaks (conventions and measured pitfalls in
``shared/docs/ROS2_WIRE.md``):

- DDS topic ``rt`` + fully qualified ROS name (``/points`` -> ``rt/points``), DDS type
  ``pkg::msg::dds_::Type_`` built from the rosbags Jazzy typestore (so the XTypes type
  information matches the message definition), plain little-endian CDR (XCDR1).
- Participant USER_DATA ``enclave=/;``, endpoint USER_DATA ``typehash=RIHS01_...;``.
- QoS as rmw maps it: reliability, history depth, durability (transient-local for latched
  topics), liveliness AUTOMATIC with an infinite lease, ``autodispose_unregistered_instances``
  false. An incompatible-QoS match is refused (as DDS/ROS 2 does) and logged with rclpy's
  wording.
- Samples move as raw CDR bytes: ``cyclonedds``' private ``ddspy_write`` / ``ddspy_take``
  (no per-byte Python); serialisation is the one message model, :mod:`lidar_registration.msgs`.
  This is private API: the version is pinned (:data:`CYCLONEDDS_VERSION`).
- ``ros_discovery_info`` (``rmw_dds_common/ParticipantEntitiesInfo``, 16-byte GIDs) lists
  this process's nodes with their readers and writers, so a ROS 2 graph shows node names.
- ``/clock`` (``rosgraph_msgs/Clock``) drives :meth:`DdsContext.now_ns` and the timers under
  ``use_sim_time``.

One process = one DDS participant (as rmw does since Foxy), shared by all its nodes. The
shipped ``config/cyclonedds.xml`` (loopback only, 4 MB socket receive buffer) is used unless
``CYCLONEDDS_URI`` is set; the domain is ``ROS_DOMAIN_ID`` (default 0).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import sys
import threading
import time
import types as _pytypes
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lidar_registration import msgs
from lidar_registration.runtime.context import (
    Context,
    PublisherHandle,
    SubscriptionHandle,
    TimerHandle,
)
from lidar_registration.runtime.qos import QoS

__all__ = ["CYCLONEDDS_VERSION", "DdsContext", "RawWriter", "RawReader", "dds_topic_name",
           "dds_type_name", "default_config", "idl_type", "DISCOVERY_TOPIC"]

_log = logging.getLogger(__name__)

#: the cyclonedds (Python) version whose private raw write/take path this module uses
CYCLONEDDS_VERSION = "11.0.1"
DISCOVERY_TOPIC = "ros_discovery_info"
_DISCOVERY_TYPE = "rmw_dds_common/msg/ParticipantEntitiesInfo"
_INFINITE_NS = 0x7FFFFFFFFFFFFFFF
_TAKE_BATCH = 32

# DDS QoS policy ids (DDS spec 2.2.3) -> rclpy's policy names, for the incompatibility log
_POLICY_NAMES = {1: "USERDATA", 2: "DURABILITY", 3: "PRESENTATION", 4: "DEADLINE",
                 5: "LATENCYBUDGET", 6: "OWNERSHIP", 8: "LIVELINESS", 10: "PARTITION",
                 11: "RELIABILITY", 12: "DESTINATIONORDER", 13: "HISTORY",
                 14: "RESOURCELIMITS", 23: "DATA_REPRESENTATION", 24: "TYPE_CONSISTENCY"}


# --------------------------------------------------------------------------------------
# cyclonedds import (lazy: the library imports no middleware)
# --------------------------------------------------------------------------------------
class _Cyclone:
    """The cyclonedds modules, imported once on first use."""

    _mods: _pytypes.SimpleNamespace | None = None

    @classmethod
    def get(cls) -> _pytypes.SimpleNamespace:
        if cls._mods is None:
            try:
                import cyclonedds
                import cyclonedds.idl.types as idl_types
                from cyclonedds import _clayer
                from cyclonedds.core import (
                    GuardCondition,
                    InstanceState,
                    Listener,
                    ReadCondition,
                    SampleState,
                    ViewState,
                    WaitSet,
                )
                from cyclonedds.domain import Domain, DomainParticipant
                from cyclonedds.idl import IdlStruct
                from cyclonedds.pub import DataWriter
                from cyclonedds.qos import Policy, Qos
                from cyclonedds.sub import DataReader
                from cyclonedds.topic import Topic
            except ImportError as e:  # pragma: no cover - depends on the install
                raise ImportError(
                    "the dds backend needs cyclonedds=="
                    f"{CYCLONEDDS_VERSION} (pip install 'lidar_registration[dds]'): {e}") from e
            try:
                from importlib.metadata import version as _dist_version

                version = _dist_version("cyclonedds")
            except Exception:  # noqa: BLE001 - unusual install
                version = getattr(cyclonedds, "__version__", "unknown")
            if version != CYCLONEDDS_VERSION:
                _log.warning("cyclonedds %s found, the dds backend is pinned to %s (it uses the "
                             "private raw write/take path)", version, CYCLONEDDS_VERSION)
            for fn in ("ddspy_write", "ddspy_write_ts", "ddspy_take"):
                if not hasattr(_clayer, fn):
                    raise ImportError(f"cyclonedds {version} lacks _clayer.{fn}; "
                                      f"install cyclonedds=={CYCLONEDDS_VERSION}")
            cls._mods = _pytypes.SimpleNamespace(
                clayer=_clayer, idl_types=idl_types, IdlStruct=IdlStruct, Domain=Domain,
                DomainParticipant=DomainParticipant, Topic=Topic, DataWriter=DataWriter,
                DataReader=DataReader, Qos=Qos, Policy=Policy, Listener=Listener,
                WaitSet=WaitSet, ReadCondition=ReadCondition, GuardCondition=GuardCondition,
                ANY=SampleState.Any | ViewState.Any | InstanceState.Any)
        return cls._mods


# --------------------------------------------------------------------------------------
# names, types, QoS
# --------------------------------------------------------------------------------------
def dds_topic_name(ros_topic: str) -> str:
    """DDS topic of a fully qualified ROS topic: ``/points`` -> ``rt/points``."""
    if not ros_topic.startswith("/"):
        raise ValueError(f"topic '{ros_topic}' is not fully qualified")
    return "rt" + ros_topic


def dds_type_name(typename: str) -> str:
    """DDS type of a ROS type: ``sensor_msgs/msg/PointCloud2`` ->
    ``sensor_msgs::msg::dds_::PointCloud2_``."""
    parts = typename.split("/")
    if len(parts) != 3:
        raise ValueError(f"'{typename}' is not a pkg/msg/Type name")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


_IDL_CACHE: dict[str, type] = {}
_IDL_LOCK = threading.Lock()


def idl_type(typename: str) -> type:
    """A cyclonedds ``IdlStruct`` class for ROS type ``typename`` (from ``msgs.TYPESTORE``).

    Only its type name and type information go on the wire (samples are raw CDR from
    :mod:`lidar_registration.msgs`); its ``serialize`` yields the same bytes as rosbags.
    """
    with _IDL_LOCK:
        return _idl_type_locked(typename)


def _idl_type_locked(typename: str) -> type:
    if typename in _IDL_CACHE:
        return _IDL_CACHE[typename]
    import dataclasses

    from rosbags.typesys.base import Nodetype

    cy = _Cyclone.get()
    t = cy.idl_types
    base = {"bool": bool, "byte": t.uint8, "char": t.uint8, "int8": t.int8, "uint8": t.uint8,
            "int16": t.int16, "uint16": t.uint16, "int32": t.int32, "uint32": t.uint32,
            "int64": t.int64, "uint64": t.uint64, "float32": t.float32, "float64": t.float64,
            "float": t.float32, "double": t.float64, "string": str}

    def annotation(node: tuple) -> Any:
        kind, detail = node
        if kind == Nodetype.BASE:
            name, bound = detail
            if name in ("string", "wstring"):
                return t.bounded_str[bound] if bound else str
            return base[name]
        if kind == Nodetype.NAME:
            return _idl_type_locked(detail)
        if kind == Nodetype.ARRAY:
            sub, n = detail
            return t.array[annotation(sub), n]
        if kind == Nodetype.SEQUENCE:
            sub, n = detail
            return t.sequence[annotation(sub), n] if n else t.sequence[annotation(sub)]
        raise ValueError(f"{typename}: unsupported field node {node!r}")

    try:
        _consts, fields = msgs.TYPESTORE.fielddefs[typename]
    except KeyError:
        raise ValueError(f"unknown message type '{typename}'") from None
    annotations = {fname: annotation(fdef) for fname, fdef in fields}
    cls = _pytypes.new_class(typename.replace("/", "__"), (cy.IdlStruct,),
                             {"typename": dds_type_name(typename)},
                             lambda ns: ns.update({"__annotations__": annotations}))
    cls = dataclasses.dataclass(cls)
    _IDL_CACHE[typename] = cls
    return cls


def _dds_qos(qos: QoS, user_data: bytes | None, writer: bool) -> Any:
    """The DDS QoS rmw_cyclonedds sets for a ROS QoS profile."""
    cy = _Cyclone.get()
    P = cy.Policy
    policies = [
        P.Reliability.Reliable(max_blocking_time=_INFINITE_NS) if qos.reliable
        else P.Reliability.BestEffort,
        P.History.KeepAll if qos.keep_all else P.History.KeepLast(depth=max(1, qos.depth)),
        P.Durability.TransientLocal if qos.transient_local else P.Durability.Volatile,
        P.Liveliness.Automatic(lease_duration=_INFINITE_NS),
        P.DataRepresentation(use_cdrv0_representation=True),
    ]
    if writer:
        policies.append(P.WriterDataLifecycle(autodispose=False))
    if user_data is not None:
        policies.append(P.Userdata(data=user_data))
    return cy.Qos(*policies)


def _repo_config() -> Path | None:
    candidates = [Path(__file__).resolve().parents[2] / "config" / "cyclonedds.xml",
                  Path(sys.prefix) / "share" / "lidar_registration" / "config" / "cyclonedds.xml"]
    for c in candidates:
        if c.is_file():
            return c
    return None


def default_config() -> str | None:
    """The Cyclone configuration to use: None when ``CYCLONEDDS_URI`` is set (Cyclone reads it
    itself), else the shipped loopback-only ``config/cyclonedds.xml`` as an XML string."""
    if os.environ.get("CYCLONEDDS_URI"):
        return None
    path = _repo_config()
    if path is None:
        raise FileNotFoundError("config/cyclonedds.xml not found and CYCLONEDDS_URI not set")
    return path.read_text()


def _delete_entity(entity: Any) -> None:
    """Delete a cyclonedds entity now (the Python wrapper keeps every entity in a registry, so
    dropping the reference is not enough)."""
    if entity is None:
        return
    try:
        entity.__del__()
    except Exception:  # noqa: BLE001 - already deleted with its parent
        pass


def _pad4(data: bytes) -> bytes:
    pad = (-len(data)) % 4
    return data + b"\0" * pad if pad else data


# one Domain per domain id per process (Cyclone refuses to create a domain twice)
_DOMAINS: dict[int, list] = {}
_DOMAINS_LOCK = threading.Lock()


def _acquire_domain(domain_id: int, config: str | None) -> None:
    cy = _Cyclone.get()
    with _DOMAINS_LOCK:
        entry = _DOMAINS.get(domain_id)
        if entry is None:
            dom = cy.Domain(domain_id, config) if config is not None else None
            _DOMAINS[domain_id] = [dom, 1]
        else:
            entry[1] += 1


def _release_domain(domain_id: int) -> None:
    with _DOMAINS_LOCK:
        entry = _DOMAINS.get(domain_id)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            _DOMAINS.pop(domain_id)
            _delete_entity(entry[0])


# --------------------------------------------------------------------------------------
# raw endpoints
# --------------------------------------------------------------------------------------
class RawWriter(PublisherHandle):
    """A DataWriter taking CDR bytes (with encapsulation header); ``publish`` takes a message."""

    def __init__(self, ctx: DdsContext, topic: str, typename: str, qos: QoS) -> None:
        cy = _Cyclone.get()
        self.topic = topic
        self.typename = typename
        self.qos = qos
        self._ctx = ctx
        dtopic = ctx._topic(topic, typename)
        user_data = f"typehash={msgs.type_hash(typename)};".encode()
        self._listener = cy.Listener(on_offered_incompatible_qos=self._on_incompatible)
        self._writer = cy.DataWriter(ctx._participant, dtopic,
                                     qos=_dds_qos(qos, user_data, writer=True),
                                     listener=self._listener)
        self.gid = self._writer.guid.bytes
        self.incompatible_count = 0
        self.count = 0

    def _on_incompatible(self, _writer: Any, status: Any) -> None:
        self.incompatible_count = int(status.total_count)
        policy = _POLICY_NAMES.get(int(status.last_policy_id), str(status.last_policy_id))
        _log.warning("New subscription discovered on topic '%s', requesting incompatible QoS. "
                     "No messages will be sent to it. Last incompatible policy: %s",
                     self.topic, policy)

    def write(self, data: bytes, timestamp_ns: int | None = None) -> None:
        """Write one serialised sample (CDR with its 4-byte encapsulation header)."""
        cl = _Cyclone.get().clayer
        data = _pad4(bytes(data))
        ret = (cl.ddspy_write(self._writer._ref, data) if timestamp_ns is None
               else cl.ddspy_write_ts(self._writer._ref, data, int(timestamp_ns)))
        if ret < 0:
            raise RuntimeError(f"dds write on '{self.topic}' failed (retcode {ret})")
        self.count += 1

    def publish(self, msg: Any) -> None:
        self.write(msgs.serialize(msg, self.typename))

    def matched_count(self) -> int:
        """Number of currently matched readers (remote and local)."""
        return int(self._writer.get_publication_matched_status().current_count)

    def destroy(self) -> None:
        self._ctx._destroy_endpoint(self)

    def _delete(self) -> None:
        w, self._writer = self._writer, None
        if w is not None:
            _delete_entity(w)


class RawReader(SubscriptionHandle):
    """A DataReader handing out CDR bytes; the context's spin calls ``callback``."""

    def __init__(self, ctx: DdsContext, topic: str, typename: str, qos: QoS,
                 callback: Callable[[Any], None] | None, raw: bool,
                 dds_topic: str | None = None) -> None:
        cy = _Cyclone.get()
        self.topic = topic
        self.typename = typename
        self.qos = qos
        self.callback = callback
        self.raw = raw
        self._ctx = ctx
        dtopic = ctx._topic(topic, typename, dds_topic)
        user_data = f"typehash={msgs.type_hash(typename)};".encode()
        self._listener = cy.Listener(on_requested_incompatible_qos=self._on_incompatible)
        self._reader = cy.DataReader(ctx._participant, dtopic,
                                     qos=_dds_qos(qos, user_data, writer=False),
                                     listener=self._listener)
        self.condition = cy.ReadCondition(self._reader, cy.ANY)
        self.gid = self._reader.guid.bytes
        self.incompatible_count = 0
        self.count = 0

    def _on_incompatible(self, _reader: Any, status: Any) -> None:
        self.incompatible_count = int(status.total_count)
        policy = _POLICY_NAMES.get(int(status.last_policy_id), str(status.last_policy_id))
        _log.warning("New publisher discovered on topic '%s', offering incompatible QoS. "
                     "No messages will be received from it. Last incompatible policy: %s",
                     self.topic, policy)

    def take(self, max_samples: int = _TAKE_BATCH) -> list[tuple[bytes, int]]:
        """Take up to ``max_samples`` valid samples: ``[(cdr_bytes, source_timestamp_ns)]``."""
        cy = _Cyclone.get()
        if self._reader is None:
            return []
        ret = cy.clayer.ddspy_take(self._reader._ref, cy.ANY, max_samples)
        if isinstance(ret, int):
            raise RuntimeError(f"dds take on '{self.topic}' failed (retcode {ret})")
        out = [(data, int(info.source_timestamp)) for data, info in ret if info.valid_data]
        self.count += len(out)
        return out

    def matched_count(self) -> int:
        return int(self._reader.get_subscription_matched_status().current_count)

    def destroy(self) -> None:
        self._ctx._destroy_endpoint(self)

    def _delete(self) -> None:
        r, self._reader = self._reader, None
        if r is not None:
            _delete_entity(self.condition)
            _delete_entity(r)


@dataclass
class _Timer(TimerHandle):
    period_ns: int
    callback: Callable[[], None]
    next_ns: int
    id: int
    cancelled: bool = False
    ctx: Any = field(default=None, repr=False)

    def cancel(self) -> None:
        self.cancelled = True

    def __lt__(self, other: _Timer) -> bool:
        return (self.next_ns, self.id) < (other.next_ns, other.id)


@dataclass
class _NodeEntities:
    namespace: str
    name: str
    readers: list[bytes] = field(default_factory=list)
    writers: list[bytes] = field(default_factory=list)


# --------------------------------------------------------------------------------------
# the context
# --------------------------------------------------------------------------------------
class DdsContext(Context):
    """Runtime backend on Cyclone DDS (one DDS participant for every node of the process).

    ``domain_id`` defaults to ``ROS_DOMAIN_ID`` (0), ``config`` to :func:`default_config`.
    ``spin()`` runs callbacks and timers on the calling thread until :meth:`shutdown`
    (callable from any thread or a signal handler).
    """

    name = "dds"

    def __init__(self, domain_id: int | None = None, config: str | None = None,
                 use_sim_time: bool = False, enclave: str = "/") -> None:
        super().__init__()
        cy = _Cyclone.get()
        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        if not 0 <= domain_id <= 232:
            raise ValueError(f"ROS domain id {domain_id} outside 0..232")
        self.domain_id = domain_id
        self.use_sim_time = use_sim_time
        self._config = config if config is not None else default_config()
        _acquire_domain(domain_id, self._config)
        self._participant = cy.DomainParticipant(
            domain_id, qos=cy.Qos(cy.Policy.Userdata(data=f"enclave={enclave};".encode())))
        self.gid = self._participant.guid.bytes
        self._lock = threading.RLock()
        self._topics: dict[str, tuple[Any, str]] = {}
        self._readers: list[RawReader] = []
        self._writers: list[RawWriter] = []
        self._timers: list[_Timer] = []
        self._timer_ids = itertools.count()
        self._entities: dict[int, _NodeEntities] = {}
        self._waitset = cy.WaitSet(self._participant)
        self._guard = cy.GuardCondition(self._participant)
        self._waitset.attach(self._guard)
        self._shutdown = threading.Event()
        self._closed = False
        self._sim_ns = 0
        self._clock_reader: RawReader | None = None
        self._discovery_reader: RawReader | None = None
        self._remote_nodes: dict[bytes, list[tuple[str, str]]] = {}
        self._discovery_writer = RawWriter(self, "/" + DISCOVERY_TOPIC, _DISCOVERY_TYPE,
                                           QoS(reliable=True, transient_local=True, depth=1))
        # keyless topic: one history for all writers, so keep a deep one
        self._discovery_reader = RawReader(
            self, "/" + DISCOVERY_TOPIC, _DISCOVERY_TYPE,
            QoS(reliable=True, transient_local=True, depth=256), None, raw=True,
            dds_topic=DISCOVERY_TOPIC)
        self._publish_graph()
        if use_sim_time:
            self._ensure_clock()

    # -- Context interface ------------------------------------------------------------
    def register_node(self, node: Any) -> None:
        super().register_node(node)
        with self._lock:
            self._entities[id(node)] = _NodeEntities(
                namespace=getattr(node, "get_namespace", lambda: "/")(), name=node.get_name())
        if self.use_sim_time:
            self._ensure_clock()
        self._publish_graph()

    def unregister_node(self, node: Any) -> None:
        super().unregister_node(node)
        with self._lock:
            self._entities.pop(id(node), None)
        self._publish_graph()

    def create_publisher(self, node: Any, typename: str, topic: str, qos: QoS) -> RawWriter:
        w = RawWriter(self, topic, typename, qos)
        with self._lock:
            self._writers.append(w)
            ent = self._entities.get(id(node)) if node is not None else None
            if ent is not None:
                ent.writers.append(w.gid)
        self._publish_graph()
        return w

    def create_subscription(self, node: Any, typename: str, topic: str,
                            callback: Callable[[Any], None], qos: QoS) -> RawReader:
        return self._add_reader(node, typename, topic, callback, qos, raw=False)

    def create_raw_subscription(self, node: Any, typename: str, topic: str,
                                callback: Callable[[bytes, int], None], qos: QoS) -> RawReader:
        """Like :meth:`create_subscription`, but ``callback(cdr_bytes, source_stamp_ns)``
        gets the serialised sample (``record``, benchmarks)."""
        return self._add_reader(node, typename, topic, callback, qos, raw=True)

    def create_timer(self, node: Any, period_ns: int, callback: Callable[[], None]) -> _Timer:
        if period_ns <= 0:
            raise ValueError("timer period must be positive")
        t = _Timer(period_ns=int(period_ns), callback=callback,
                   next_ns=self.now_ns() + int(period_ns), id=next(self._timer_ids), ctx=self)
        with self._lock:
            heapq.heappush(self._timers, t)
        self._guard.set(True)
        return t

    def now_ns(self) -> int:
        if self.use_sim_time:
            return self._sim_ns
        return time.time_ns()

    # -- internals --------------------------------------------------------------------
    def _topic(self, ros_topic: str, typename: str, dds_topic: str | None = None) -> Any:
        name = dds_topic or (DISCOVERY_TOPIC if ros_topic == "/" + DISCOVERY_TOPIC
                             else dds_topic_name(ros_topic))
        with self._lock:
            have = self._topics.get(name)
            if have is not None:
                if have[1] != typename:
                    raise ValueError(f"topic '{ros_topic}' already has type '{have[1]}', "
                                     f"not '{typename}'")
                return have[0]
            topic = _Cyclone.get().Topic(self._participant, name, idl_type(typename))
            self._topics[name] = (topic, typename)
            return topic

    def _add_reader(self, node: Any, typename: str, topic: str, callback: Any, qos: QoS,
                    raw: bool) -> RawReader:
        r = RawReader(self, topic, typename, qos, callback, raw)
        with self._lock:
            self._readers.append(r)
            self._waitset.attach(r.condition)
            ent = self._entities.get(id(node)) if node is not None else None
            if ent is not None:
                ent.readers.append(r.gid)
        self._guard.set(True)
        self._publish_graph()
        return r

    def _destroy_endpoint(self, ep: RawReader | RawWriter) -> None:
        with self._lock:
            if isinstance(ep, RawReader):
                if ep not in self._readers:
                    return
                self._readers.remove(ep)
                try:
                    self._waitset.detach(ep.condition)
                except Exception:  # noqa: BLE001 - already gone
                    pass
            else:
                if ep not in self._writers:
                    return
                self._writers.remove(ep)
            for ent in self._entities.values():
                for lst in (ent.readers, ent.writers):
                    if ep.gid in lst:
                        lst.remove(ep.gid)
        ep._delete()
        if not self._closed:
            self._publish_graph()

    def _ensure_clock(self) -> None:
        if self._clock_reader is None:
            # rclpy's TimeSource: best-effort, depth 1 (matches reliable /clock writers too)
            self._clock_reader = self._add_reader(
                None, "rosgraph_msgs/msg/Clock", "/clock", self._on_clock,
                QoS(reliable=False, depth=1), raw=False)

    def _on_clock(self, msg: Any) -> None:
        ns = msgs.stamp_to_ns(msg.clock)
        if ns < self._sim_ns:
            # time went backwards (bag loop): reschedule timers from the new time
            with self._lock:
                for t in self._timers:
                    t.next_ns = ns + t.period_ns
                heapq.heapify(self._timers)
        self._sim_ns = ns

    def _publish_graph(self) -> None:
        """Publish this participant's ``ros_discovery_info`` (nodes and their endpoints)."""
        Gid = msgs.get_type("rmw_dds_common/msg/Gid")
        NodeInfo = msgs.get_type("rmw_dds_common/msg/NodeEntitiesInfo")
        Info = msgs.get_type(_DISCOVERY_TYPE)
        import numpy as np

        def gid(b: bytes) -> Any:
            return Gid(data=np.frombuffer(b.ljust(16, b"\0")[:16], dtype=np.uint8).copy())

        with self._lock:
            nodes = [NodeInfo(node_namespace=e.namespace, node_name=e.name,
                              reader_gid_seq=[gid(g) for g in e.readers],
                              writer_gid_seq=[gid(g) for g in e.writers])
                     for e in self._entities.values()]
        writer = getattr(self, "_discovery_writer", None)
        if writer is not None:
            writer.write(msgs.serialize(Info(gid=gid(self.gid), node_entities_info_seq=nodes),
                                        _DISCOVERY_TYPE))

    def discovered_nodes(self) -> list[str]:
        """Fully qualified names of the nodes other participants announce on
        ``ros_discovery_info`` (what ``ros2 node list`` would show of them)."""
        for data, _ts in self._discovery_reader.take(256):
            info = msgs.deserialize(data, _DISCOVERY_TYPE)
            key = bytes(info.gid.data)
            if key == self.gid:
                continue
            self._remote_nodes[key] = [(n.node_namespace, n.node_name)
                                       for n in info.node_entities_info_seq]
        out = []
        for nodes in self._remote_nodes.values():
            for ns, name in nodes:
                out.append(ns.rstrip("/") + "/" + name)
        return sorted(out)

    def discovered_publications(self) -> list[dict[str, Any]]:
        """ROS topics other participants publish (from DDS discovery): ``[{topic, typename,
        qos: QoS, participant}]``, own writers excluded; ``typename`` is the ROS name
        (``pkg/msg/Type``) or None for a non-ROS DDS type."""
        cy = _Cyclone.get()
        if getattr(self, "_pub_builtin", None) is None:
            from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

            self._pub_builtin = BuiltinDataReader(self._participant, BuiltinTopicDcpsPublication)
        own = self._participant.guid
        P = cy.Policy
        out = []
        for s in self._pub_builtin.read(1024):
            if (s.participant_key == own or not s.topic_name or not s.type_name
                    or not s.topic_name.startswith("rt/")):
                continue
            typename = None
            parts = s.type_name.split("::")
            if len(parts) == 4 and parts[2] == "dds_" and parts[3].endswith("_"):
                typename = f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"
            q = s.qos
            reliable = not isinstance(q[P.Reliability], type(P.Reliability.BestEffort)) \
                if P.Reliability in q else True
            transient = (P.Durability in q and q[P.Durability] == P.Durability.TransientLocal)
            hist = q[P.History] if P.History in q else None
            depth = getattr(hist, "depth", 10)
            out.append({"topic": s.topic_name[2:], "typename": typename,
                        "qos": QoS(reliable=reliable, transient_local=transient,
                                   depth=max(1, int(depth))),
                        "participant": str(s.participant_key)})
        return out

    # -- executor ---------------------------------------------------------------------
    def spin_once(self, timeout_s: float = 0.1) -> int:
        """Wait up to ``timeout_s`` for data or a due timer, run the callbacks; returns the
        number of callbacks run."""
        with self._lock:
            next_due = self._timers[0].next_ns if self._timers else None
        timeout_ns = int(timeout_s * 1e9)
        if next_due is not None and not self.use_sim_time:
            timeout_ns = max(0, min(timeout_ns, next_due - self.now_ns()))
        if timeout_ns > 0:
            self._waitset.wait(timeout_ns)
        self._guard.set(False)
        n = 0
        with self._lock:
            readers = list(self._readers)
        # take what every reader holds, then dispatch in source-timestamp order: a node
        # busy with a long callback (a big cloud) then sees its IMU samples and fixes in
        # the order they were published, not all IMU first (which made fixes look late)
        ready: list[tuple[int, int, RawReader, bytes]] = []
        for r in readers:
            while True:
                samples = r.take()
                if not samples:
                    break
                ready.extend((stamp, len(ready), r, data) for data, stamp in samples)
                if len(samples) < _TAKE_BATCH:
                    break
        ready.sort(key=lambda item: (item[0], item[1]))
        for stamp, _, r, data in ready:
            if self._shutdown.is_set():
                break
            n += 1
            self._dispatch(r, data, stamp)
        n += self._run_timers()
        return n

    def _dispatch(self, r: RawReader, data: bytes, stamp: int) -> None:
        if r.callback is None:
            return
        try:
            if r.raw:
                r.callback(data, stamp)
            else:
                try:
                    msg = msgs.deserialize(data, r.typename)
                except Exception as e:  # noqa: BLE001 - malformed sample from the wire
                    _log.error("dropping an undecodable %s sample on '%s' (%d bytes): %s",
                               r.typename, r.topic, len(data), e)
                    return
                r.callback(msg)
        except Exception:  # noqa: BLE001 - a callback error never stops the executor
            _log.exception("callback for '%s' raised", r.topic)

    def _run_timers(self) -> int:
        n = 0
        now = self.now_ns()
        while not self._shutdown.is_set():
            with self._lock:
                if not self._timers or self._timers[0].next_ns > now:
                    break
                t = heapq.heappop(self._timers)
                if t.cancelled:
                    continue
                # rclpy semantics: skip missed periods, keep the phase
                missed = max(1, (now - t.next_ns) // t.period_ns + 1)
                t.next_ns += missed * t.period_ns
                heapq.heappush(self._timers, t)
            try:
                t.callback()
            except Exception:  # noqa: BLE001
                _log.exception("timer callback raised")
            n += 1
        return n

    def spin(self) -> None:
        """Run callbacks and timers until :meth:`shutdown`."""
        while not self._shutdown.is_set():
            self.spin_once(0.1)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Spin until ``predicate()`` is true (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while not self._shutdown.is_set():
            if predicate():
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.spin_once(min(0.05, left))
        return predicate()

    def request_shutdown(self) -> None:
        """Make :meth:`spin` return (safe from signal handlers and other threads)."""
        self._shutdown.set()
        try:
            self._guard.set(True)
        except Exception:  # noqa: BLE001 - during teardown
            pass

    @property
    def is_shutdown(self) -> bool:
        return self._shutdown.is_set()

    def shutdown(self) -> None:
        """Stop spinning and delete every DDS entity of this context."""
        self.request_shutdown()
        if self._closed:
            return
        self._closed = True
        with self._lock:
            eps = list(self._readers) + list(self._writers)
            self._entities.clear()
        for ep in eps:
            self._destroy_endpoint(ep)
        if self._discovery_reader is not None:
            self._discovery_reader._delete()
        if self._discovery_writer is not None:
            self._discovery_writer._delete()
            self._discovery_writer = None
        self._timers.clear()
        for entity in [self._waitset, self._guard] + [t for t, _ in self._topics.values()]:
            _delete_entity(entity)
        self._topics.clear()
        _delete_entity(self._participant)
        self._participant = self._waitset = self._guard = None
        _release_domain(self.domain_id)

    def __enter__(self) -> DdsContext:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()
