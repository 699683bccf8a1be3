"""The rclpy-shaped Node that every node wrapper is written against."""

from __future__ import annotations

import logging
import time
import traceback
import zlib
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.params import (
    RESERVED_PARAMETERS,
    ParameterError,
    config_fields,
    config_from_dict,
    config_to_dict,
)
from lidar_registration.runtime.context import Context, resolve_topic
from lidar_registration.runtime.qos import QoS

__all__ = ["Node", "Parameter", "InputAccounting", "Diagnostics", "TfBuffer",
           "OK", "WARN", "ERROR", "STALE"]

OK, WARN, ERROR, STALE = 0, 1, 2, 3
_LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}


@dataclass(frozen=True)
class Parameter:
    name: str
    value: Any


class _Logger:
    """rclpy-like logger over :mod:`logging`, with ``throttle_duration_sec``."""

    def __init__(self, name: str) -> None:
        self._log = logging.getLogger(f"lidar_registration.node.{name}")
        self._last: dict[tuple[str, str], float] = {}

    def _emit(self, level: int, msg: str, throttle_duration_sec: float | None = None,
              throttle_key: str | None = None) -> None:
        if throttle_duration_sec:
            key = (str(level), throttle_key or msg)
            now = time.monotonic()
            if now - self._last.get(key, -1e18) < throttle_duration_sec:
                return
            self._last[key] = now
        self._log.log(level, msg)

    def debug(self, msg: str, **kw: Any) -> None:
        self._emit(logging.DEBUG, msg, **kw)

    def info(self, msg: str, **kw: Any) -> None:
        self._emit(logging.INFO, msg, **kw)

    def warning(self, msg: str, **kw: Any) -> None:
        self._emit(logging.WARNING, msg, **kw)

    warn = warning

    def error(self, msg: str, **kw: Any) -> None:
        self._emit(logging.ERROR, msg, **kw)

    def fatal(self, msg: str, **kw: Any) -> None:
        self._emit(logging.CRITICAL, msg, **kw)


class _Clock:
    def __init__(self, context: Context) -> None:
        self._context = context

    def now_ns(self) -> int:
        return self._context.now_ns()


class InputAccounting:
    """Every received message ends as exactly one ``used`` or one ``rejected``.

    The subscription wrapper counts ``received`` and marks the message in flight;
    inside the callback the first ``used(topic)``, ``rejected(topic, ...)`` or
    ``deferred(topic)`` for the callback's own topic settles it (a callback that
    marks nothing counts as used; one that raises is rejected as ``exception``).
    ``used``/``rejected`` for a topic with deferred messages, outside that
    message's callback, resolve one deferred message.
    """

    def __init__(self, logger: _Logger) -> None:
        self._logger = logger
        self.received: dict[str, int] = defaultdict(int)
        self.used_count: dict[str, int] = defaultdict(int)
        self.rejected_count: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.pending: dict[str, int] = defaultdict(int)
        self.last_rejection: dict[str, str] = {}
        #: callbacks that raised after settling their message (a bug indicator)
        self.callback_errors: dict[str, int] = defaultdict(int)
        self._current: str | None = None
        self._settled = True

    # called by the subscription wrapper
    def _begin(self, topic: str) -> None:
        self.received[topic] += 1
        self._current = topic
        self._settled = False

    def _end(self, exc: BaseException | None) -> None:
        topic = self._current
        self._current = None
        if topic is not None and self._settled and exc is not None:
            # the message was settled, then the callback failed: count it, do not hide it
            self.callback_errors[topic] += 1
            self._logger.error(f"callback for '{topic}' failed after settling its message: "
                               f"{type(exc).__name__}: {exc}", throttle_duration_sec=2.0,
                               throttle_key=f"{topic}:late_exception")
        if topic is None or self._settled:
            self._settled = True
            return
        self._settled = True
        if exc is not None:
            self._reject(topic, "exception", f"{type(exc).__name__}: {exc}")
        else:
            self.used_count[topic] += 1

    def _claims_current(self, topic: str) -> bool:
        if self._current == topic and not self._settled:
            self._settled = True
            return True
        return False

    def _resolve_pending(self, topic: str) -> None:
        if self.pending[topic] > 0:
            self.pending[topic] -= 1
        else:
            self._logger.warning(f"accounting: '{topic}' resolved with nothing pending",
                                 throttle_duration_sec=10.0)

    def used(self, topic: str) -> None:
        if not self._claims_current(topic):
            self._resolve_pending(topic)
        self.used_count[topic] += 1

    def _reject(self, topic: str, reason: str, detail: str) -> None:
        self.rejected_count[topic][reason] += 1
        self.last_rejection[topic] = f"{reason}: {detail}" if detail else reason
        self._logger.error(f"rejected a message on '{topic}': {reason}"
                           + (f" ({detail})" if detail else ""),
                           throttle_duration_sec=2.0, throttle_key=f"{topic}:{reason}")

    def rejected(self, topic: str, reason: str, detail: str = "") -> None:
        if not self._claims_current(topic):
            self._resolve_pending(topic)
        self._reject(topic, reason, detail)

    def deferred(self, topic: str) -> None:
        """The message is held for later: it will be ``used`` or ``rejected`` then."""
        if self._claims_current(topic):
            self.pending[topic] += 1

    def as_dict(self) -> dict[str, Any]:
        topics = sorted(set(self.received) | set(self.used_count) | set(self.rejected_count))
        out = {}
        for t in topics:
            rej = dict(self.rejected_count.get(t, {}))
            out[t] = {"received": self.received.get(t, 0), "used": self.used_count.get(t, 0),
                      "rejected": sum(rej.values()), "rejected_by_reason": rej,
                      "pending": self.pending.get(t, 0),
                      "callback_errors": self.callback_errors.get(t, 0)}
        return out

    def balanced(self) -> bool:
        """received == used + rejected + pending on every topic."""
        return all(v["received"] == v["used"] + v["rejected"] + v["pending"]
                   for v in self.as_dict().values())


class Diagnostics:
    """Key-values and a level, published on ``/diagnostics`` once a second."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self.values: dict[str, Any] = {}
        self._level = OK
        self._message = "ok"

    def set(self, key: str, value: Any) -> None:
        self.values[key] = value

    def level(self, level: int, message: str) -> None:
        self._level = level
        self._message = message

    def status_message(self) -> Any:
        values = dict(self.values)
        for topic, c in self._node.inputs.as_dict().items():
            values[f"input {topic} received"] = c["received"]
            values[f"input {topic} used"] = c["used"]
            values[f"input {topic} rejected"] = c["rejected"]
            for reason, n in c["rejected_by_reason"].items():
                values[f"input {topic} rejected {reason}"] = n
            if c["pending"]:
                values[f"input {topic} pending"] = c["pending"]
            if c["callback_errors"]:
                values[f"input {topic} callback errors"] = c["callback_errors"]
        level, message = self._level, self._message
        if level == OK and any(c["rejected"] for c in self._node.inputs.as_dict().values()):
            last = "; ".join(f"{t}: {r}" for t, r in self._node.inputs.last_rejection.items())
            level, message = WARN, f"inputs rejected ({last})"
        kv = [msgs.KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
        return msgs.DiagnosticStatus(level=level,
                                     name=f"{self._node.get_name()}", message=message,
                                     hardware_id=self._node.get_name(), values=kv)

    def as_dict(self) -> dict[str, Any]:
        return {"level": _LEVEL_NAMES[self._level], "message": self._message,
                "values": {k: v for k, v in self.values.items()}}


RECENT_STAMPS = 8


def _header_problem(msg: Any, recent: deque) -> tuple[str, str] | None:
    """The runtime's own checks of a stamped input, before the node sees it.

    ``bad_stamp``: ``nanosec`` outside [0, 1e9) (a malformed Time, never normalised
    silently). ``duplicate_stamp``: the same (frame_id, stamp) as one of the last
    ``RECENT_STAMPS`` messages received on this topic, and for messages with a ``data``
    payload (clouds) the same payload too (its length and a CRC of its first and last
    64 KiB: some drivers stamp several different sweeps alike, which is no duplicate), so
    a re-sent message is processed once, by every node. Messages without a header pass.
    """
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    nanosec = int(stamp.nanosec)
    if not 0 <= nanosec < 1_000_000_000:
        return "bad_stamp", f"header.stamp.nanosec = {nanosec} outside [0, 1e9)"
    key: tuple = (str(header.frame_id), msgs.stamp_to_ns(stamp))
    data = getattr(msg, "data", None)
    if data is not None:
        try:
            view = memoryview(data).cast("B")
            key += (len(view), zlib.crc32(view[-65536:], zlib.crc32(view[:65536])))
        except (TypeError, ValueError):
            key += (id(data),)
    if key in recent:
        return "duplicate_stamp", f"'{key[0]}' at {key[1]} ns received twice"
    recent.append(key)
    return None


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, np.floating):
        return f"{float(v):.6g}"
    return str(v)


class TfBuffer:
    """Transforms from ``/tf`` and ``/tf_static``; ``lookup(target, source, stamp_ns)``
    returns ``T_target_source`` (4x4) or None. Chains of frames are followed."""

    def __init__(self, node: Node, cache_s: float = 10.0) -> None:
        from lidar_registration.msgs.convert import transform_to_matrix

        self._to_T = transform_to_matrix
        self._static: dict[tuple[str, str], np.ndarray] = {}
        self._dynamic: dict[tuple[str, str], deque] = {}
        self._cache_ns = int(cache_s * 1e9)
        node.create_subscription("tf2_msgs/msg/TFMessage", "/tf", self._on_tf, QoS.default(100),
                                 accounted=False)
        node.create_subscription("tf2_msgs/msg/TFMessage", "/tf_static", self._on_static,
                                 QoS.transient_local(100), accounted=False)

    def _on_tf(self, msg: Any) -> None:
        for tf in msg.transforms:
            key = (tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"))
            try:
                T = self._to_T(tf.transform)
            except ValueError:
                continue
            dq = self._dynamic.setdefault(key, deque())
            stamp = msgs.stamp_to_ns(tf.header.stamp)
            if dq and stamp < dq[-1][0]:
                dq.clear()  # time went backwards: drop the history
            dq.append((stamp, T))
            while dq and dq[-1][0] - dq[0][0] > self._cache_ns:
                dq.popleft()

    def _on_static(self, msg: Any) -> None:
        for tf in msg.transforms:
            try:
                self._static[(tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"))] = \
                    self._to_T(tf.transform)
            except ValueError:
                continue

    def set_static(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        self._static[(parent, child)] = np.asarray(T_parent_child, float)

    def _edge(self, parent: str, child: str, stamp_ns: int | None) -> np.ndarray | None:
        if (parent, child) in self._static:
            return self._static[(parent, child)]
        dq = self._dynamic.get((parent, child))
        if not dq:
            return None
        if stamp_ns is None:
            return dq[-1][1]
        stamps = [s for s, _ in dq]
        i = int(np.searchsorted(stamps, stamp_ns))
        if i == 0:
            return dq[0][1] if stamps[0] == stamp_ns else None
        if i >= len(dq):
            return None
        from scipy.spatial.transform import Rotation, Slerp

        (s0, T0), (s1, T1) = dq[i - 1], dq[i]
        w = (stamp_ns - s0) / (s1 - s0)
        rot = Slerp([0.0, 1.0], Rotation.from_matrix([T0[:3, :3], T1[:3, :3]]))([w])
        T = np.eye(4)
        T[:3, :3] = rot.as_matrix()[0]
        T[:3, 3] = (1 - w) * T0[:3, 3] + w * T1[:3, 3]
        return T

    def frames(self) -> set[str]:
        keys = list(self._static) + list(self._dynamic)
        return {k[0] for k in keys} | {k[1] for k in keys}

    def lookup(self, target: str, source: str, stamp_ns: int | None = None
               ) -> np.ndarray | None:
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        # breadth-first search over edges in both directions
        edges: dict[str, list[tuple[str, bool]]] = defaultdict(list)
        for p, c in list(self._static) + list(self._dynamic):
            edges[p].append((c, True))
            edges[c].append((p, False))
        prev: dict[str, tuple[str, bool]] = {target: ("", True)}
        queue = deque([target])
        while queue:
            f = queue.popleft()
            if f == source:
                break
            for g, forward in edges[f]:
                if g not in prev:
                    prev[g] = (f, forward)
                    queue.append(g)
        if source not in prev:
            return None
        T = np.eye(4)
        f = source
        while f != target:
            parent, forward = prev[f]
            E = self._edge(parent, f, stamp_ns) if forward else self._edge(f, parent, stamp_ns)
            if E is None:
                return None
            T = (E if forward else _inv(E)) @ T
            f = parent
        return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class _TfBroadcaster:
    def __init__(self, node: Node, static: bool) -> None:
        from lidar_registration.msgs.convert import make_tf_message, make_transform_stamped

        self._make = make_transform_stamped
        self._tfmsg = make_tf_message
        self._static = static
        self._sent: dict[tuple[str, str], Any] = {}
        topic = "/tf_static" if static else "/tf"
        qos = QoS.transient_local(1) if static else QoS.default(100)
        self._pub = node.create_publisher("tf2_msgs/msg/TFMessage", topic, qos)

    def send(self, T_parent_child: np.ndarray, parent: str, child: str, stamp_ns: int,
             quat_xyzw: np.ndarray | None = None) -> None:
        """Broadcast ``T_parent_child`` (``quat_xyzw``: its rotation as a quaternion, if
        the caller has it already)."""
        tf = self._make(T_parent_child, parent, child, stamp_ns, quat_xyzw)
        if self._static:
            # latched: one message holding every static transform sent so far
            self._sent[(parent, child)] = tf
            self._pub.publish(self._tfmsg(list(self._sent.values())))
        else:
            self._pub.publish(self._tfmsg([tf]))


class _Publisher:
    def __init__(self, handle: Any, typename: str, topic: str, qos: QoS) -> None:
        self._handle = handle
        self.msg_type = typename
        self.topic_name = topic
        self.qos_profile = qos
        self.count = 0

    def publish(self, msg: Any) -> None:
        self.count += 1
        self._handle.publish(msg)

    def destroy(self) -> None:
        self._handle.destroy()


class Node:
    """rclpy-shaped node on a pluggable backend (see ``runtime.context.Context``).

    When the outermost ``__init__`` of a subclass returns, any parameter override that
    the node never declared raises :class:`ParameterError` (a typo in a YAML file must not
    pass silently), whatever order the node declared its parameters in.
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None or getattr(init, "_checks_overrides", False):
            return

        def __init__(self: Node, *args: Any, **kw: Any) -> None:
            depth = getattr(self, "_init_depth", 0)
            self._init_depth = depth + 1
            try:
                init(self, *args, **kw)
            finally:
                self._init_depth = depth
            if depth == 0:
                self._check_overrides()

        __init__._checks_overrides = True  # type: ignore[attr-defined]
        __init__.__doc__ = init.__doc__
        __init__.__wrapped__ = init  # type: ignore[attr-defined]
        cls.__init__ = __init__  # type: ignore[method-assign]

    def _check_overrides(self) -> None:
        unknown = sorted(set(self._overrides) - set(self._parameters))
        if unknown:
            self.destroy_node()
            raise ParameterError(unknown[0], f"unknown parameter for node '{self._name}' "
                                             f"(declared: {', '.join(sorted(self._parameters))})")

    def __init__(self, node_name: str, *, context: Context | None = None,
                 namespace: str = "/", parameter_overrides: dict[str, Any] | None = None,
                 remappings: dict[str, str] | None = None,
                 shared_overrides: dict[str, Any] | None = None,
                 diagnostics_period_s: float = 1.0) -> None:
        from lidar_registration.runtime import get_default_context

        self._name = node_name
        self._namespace = namespace if namespace.startswith("/") else "/" + namespace
        self._context = context if context is not None else get_default_context()
        self._overrides = dict(parameter_overrides or {})
        #: ``/**`` parameters: applied where declared, ignored otherwise (ROS 2 semantics)
        self._shared_overrides = dict(shared_overrides or {})
        self._remappings = dict(remappings or {})
        self._parameters: dict[str, Parameter] = {}
        self._logger = _Logger(node_name)
        self._clock = _Clock(self._context)
        self._tf_buffer: TfBuffer | None = None
        self._tf_broadcaster: _TfBroadcaster | None = None
        self._static_broadcaster: _TfBroadcaster | None = None
        self._handles: list[Any] = []
        self.inputs = InputAccounting(self._logger)
        self.diagnostics = Diagnostics(self)
        self.timings: dict[str, list[float]] = defaultdict(list)
        for name, default in RESERVED_PARAMETERS.items():
            self.declare_parameter(name, default)
        self._context.use_sim_time = bool(self.get_parameter("use_sim_time").value) or \
            self._context.use_sim_time
        self._context.register_node(self)
        self._diag_pub = self.create_publisher("diagnostic_msgs/msg/DiagnosticArray",
                                               "/diagnostics", QoS.default())
        if diagnostics_period_s > 0:
            self.create_timer(diagnostics_period_s, self.publish_diagnostics)

    # -- identity -----------------------------------------------------------
    def get_name(self) -> str:
        return self._name

    def get_namespace(self) -> str:
        return self._namespace

    def get_logger(self) -> _Logger:
        return self._logger

    def get_clock(self) -> _Clock:
        return self._clock

    @property
    def context(self) -> Context:
        return self._context

    def resolve_topic_name(self, topic: str) -> str:
        return resolve_topic(topic, self._namespace, self._remappings)

    # -- parameters ---------------------------------------------------------
    def declare_parameter(self, name: str, default: Any = None) -> Parameter:
        value = self._overrides.get(name, self._shared_overrides.get(name, default))
        param = Parameter(name, value)
        self._parameters[name] = param
        return param

    def get_parameter(self, name: str) -> Parameter:
        if name not in self._parameters:
            raise ParameterError(name, "parameter not declared")
        return self._parameters[name]

    def has_parameter(self, name: str) -> bool:
        return name in self._parameters

    def declare_config(self, cls: type) -> Any:
        """Declare every field of config dataclass ``cls`` as a parameter (defaults from the
        dataclass) and return the validated config. Unknown overrides raise."""
        values = {}
        for name, _tp, default in config_fields(cls):
            values[name] = self.declare_parameter(
                name, list(default) if isinstance(default, tuple) else default).value
        cfg = config_from_dict(cls, values)
        self._config = cfg
        return cfg

    def effective_parameters(self) -> dict[str, Any]:
        """All declared parameters with their values (for saving the effective config)."""
        out = {k: p.value for k, p in self._parameters.items()}
        if getattr(self, "_config", None) is not None:
            out.update(config_to_dict(self._config))
        return out

    # -- pub / sub / timers --------------------------------------------------
    def create_publisher(self, msg_type: str, topic: str, qos: QoS | int = 10) -> _Publisher:
        qos = QoS.default(qos) if isinstance(qos, int) else qos
        resolved = self.resolve_topic_name(topic)
        handle = self._context.create_publisher(self, msg_type, resolved, qos)
        pub = _Publisher(handle, msg_type, resolved, qos)
        self._handles.append(handle)
        return pub

    def create_subscription(self, msg_type: str, topic: str, callback: Callable[[Any], None],
                            qos: QoS | int = 10, *, accounted: bool = True) -> Any:
        """``accounted=False``: the runtime's own subscriptions (the TF buffer), which are not
        the node's inputs and stay out of its accounting and timings."""
        qos = QoS.default(qos) if isinstance(qos, int) else qos
        resolved = self.resolve_topic_name(topic)
        label = topic
        internal = not accounted

        recent: deque[tuple] = deque(maxlen=RECENT_STAMPS)

        def wrapped(msg: Any) -> None:
            if internal:
                callback(msg)
                return
            self.inputs._begin(label)
            t0 = time.perf_counter()
            exc: BaseException | None = None
            try:
                problem = _header_problem(msg, recent)
                if problem is not None:
                    self.inputs.rejected(label, *problem)
                    return
                callback(msg)
            except Exception as e:  # a node keeps running whatever one message does
                exc = e
                self._logger.error(f"callback for '{label}' raised: {e}\n"
                                   + traceback.format_exc(limit=4),
                                   throttle_duration_sec=5.0, throttle_key=f"exc:{label}")
            finally:
                self.timings[label].append(time.perf_counter() - t0)
                if len(self.timings[label]) > 100_000:
                    del self.timings[label][:50_000]
                self.inputs._end(exc)

        handle = self._context.create_subscription(self, msg_type, resolved, wrapped, qos)
        self._handles.append(handle)
        return handle

    def create_timer(self, timer_period_sec: float, callback: Callable[[], None]) -> Any:
        period_ns = int(round(timer_period_sec * 1e9))
        if period_ns <= 0:
            raise ValueError("timer period must be positive")

        def wrapped() -> None:
            try:
                callback()
            except Exception as e:
                self._logger.error(f"timer callback raised: {e}\n"
                                   + traceback.format_exc(limit=4),
                                   throttle_duration_sec=5.0, throttle_key="exc:timer")

        handle = self._context.create_timer(self, period_ns, wrapped)
        self._handles.append(handle)
        return handle

    # -- TF --------------------------------------------------------------------
    def tf_buffer(self) -> TfBuffer:
        if self._tf_buffer is None:
            self._tf_buffer = TfBuffer(self)
        return self._tf_buffer

    def tf_broadcaster(self) -> _TfBroadcaster:
        if self._tf_broadcaster is None:
            self._tf_broadcaster = _TfBroadcaster(self, static=False)
        return self._tf_broadcaster

    def static_tf_broadcaster(self) -> _TfBroadcaster:
        if self._static_broadcaster is None:
            self._static_broadcaster = _TfBroadcaster(self, static=True)
        return self._static_broadcaster

    # -- diagnostics / results ---------------------------------------------------
    def publish_diagnostics(self) -> None:
        self.update_diagnostics()
        status = self.diagnostics.status_message()
        self._diag_pub.publish(msgs.DiagnosticArray(
            header=msgs.make_header(self._clock.now_ns(), ""), status=[status]))

    def update_diagnostics(self) -> None:
        """Override to refresh ``self.diagnostics`` values before each publication."""

    def summary(self) -> dict[str, Any]:
        """Node-specific results for reports (override)."""
        return {}

    def timing_summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for label, ts in self.timings.items():
            if ts:
                arr = np.asarray(ts) * 1e3
                out[label] = {"count": len(arr), "mean_ms": float(arr.mean()),
                              "p50_ms": float(np.percentile(arr, 50)),
                              "p95_ms": float(np.percentile(arr, 95)),
                              "max_ms": float(arr.max()), "total_s": float(arr.sum() / 1e3)}
        return out

    def finalize(self, output_dir: Path) -> dict[str, str]:
        """Write this node's products into ``output_dir`` at the end of a run (override)."""
        return {}

    def destroy_node(self) -> None:
        for h in self._handles:
            for meth in ("destroy", "cancel"):
                fn = getattr(h, meth, None)
                if fn is not None:
                    try:
                        fn()
                    except Exception:  # noqa: BLE001 - best effort teardown
                        pass
                    break
        self._handles.clear()
        self._context.unregister_node(self)
