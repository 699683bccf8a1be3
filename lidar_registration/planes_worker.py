"""The planar map's EM in a process of its own (a second CPU beside the registration).

The online planar map (:mod:`lidar_registration.planes`) only consumes the registered
keyframes: nothing of the registration waits for it. :class:`PlanarMapWorker` keeps the
map's keyframe policy here (:meth:`OnlinePlanarMap.prepare`) and sends each batch of
new points to a worker process that subsamples them and applies the EM step
(:meth:`OnlinePlanarMap.apply`), in order; reading the planes (``planes``, ``steps``,
``to_json``) waits until the worker has applied every batch sent so far. The planes are
therefore the same as with the map in this process, update for update (tested).

The worker is a fresh interpreter (``python -m lidar_registration.planes_worker FD``, no
fork of a process with threads, no re-import of the caller's ``__main__``), connected by
a socket pair, started by the first update (a map that is never fed costs no process);
batches wait here until it is ready (~0.5 s of imports), so the caller never blocks on
its start (a sender thread here writes to the socket: the caller never waits for the
worker to take a batch). It ends when the socket closes (this process ended, or
:meth:`close`).
If it cannot start, or dies, or an update fails in it, the map goes on in this process
from the last snapshot plus the batches sent since (kept here, up to
``history_max_bytes``, then a snapshot is fetched): nothing accepted is lost; the reason
is in :attr:`PlanarMapWorker.error` (the map_building node puts it on /diagnostics).
"""

from __future__ import annotations

import logging
import os
import pickle
import queue
import subprocess
import sys
import threading
from multiprocessing.connection import Connection, Pipe
from typing import Any

from lidar_registration.planes import OnlinePlanarMap, PlanarBatch, PlanarMapConfig, Plane

__all__ = ["PlanarMapWorker"]

LOG = logging.getLogger(__name__)


class PlanarMapWorker:
    """An :class:`OnlinePlanarMap` whose EM steps run in a worker process (same results).

    The subset of the map's API the mapper and the node use: :meth:`update`,
    :attr:`planes`, :attr:`steps`, :meth:`to_json`, and :meth:`close`.
    """

    def __init__(self, config: PlanarMapConfig | None = None,
                 history_max_bytes: int = 256 * 2**20) -> None:
        self.config = config or PlanarMapConfig()
        self._policy = OnlinePlanarMap(self.config)   # the keyframe policy only
        self._local: OnlinePlanarMap | None = None    # the map, once running here
        self._snapshot: bytes | None = None           # pickled map before _history
        self._history: list[PlanarBatch] = []
        self._history_bytes = 0
        self.history_max_bytes = int(history_max_bytes)
        self._sent = 0                                # batches sent to the worker
        self._state: tuple[int, int, list[Plane]] | None = None  # (sent, steps, planes)
        self.error: str | None = None
        self._conn: Connection | None = None
        self._proc: subprocess.Popen | None = None
        # what goes to the worker goes through a sender thread (in order): the caller
        # never waits for the worker to take a batch
        self._outbox: queue.SimpleQueue | None = None
        self._sender: threading.Thread | None = None
        self._ready = threading.Event()   # the worker's first message arrived (or failed)
        self._send_error: str | None = None

    # ------------------------------------------------------------------ public API
    def update(self, points_map: Any, origin_map: Any) -> bool:
        """Queue one update (the keyframe policy decides here: False when skipped)."""
        # the subsample too is the worker's (12 ms for a 120k-point HDL-64 keyframe)
        batch = self._policy.prepare(points_map, origin_map, subsample=False)
        if batch is None:
            return False
        if self._local is not None:
            self._local.apply(batch)
            return True
        self._history.append(batch)
        self._history_bytes += batch.points_local.nbytes
        self._sent += 1
        try:
            if self._conn is None:
                self._start()
            if self._send_error is not None:
                raise RuntimeError(self._send_error)
            self._outbox.put(("apply", batch))
            if self._history_bytes > self.history_max_bytes:
                self._take_snapshot()
        except Exception as exc:  # noqa: BLE001 - the map goes on here
            self._fail(f"planar-map worker lost: {exc}")
        return True

    @property
    def steps(self) -> int:
        """Updates applied so far (every queued one)."""
        if self._local is not None:
            return self._local.steps
        if self._sent == 0:
            return 0
        state = self._sync()
        return state[1] if state is not None else self._local.steps

    @property
    def planes(self) -> list[Plane]:
        """The surfaces after every queued update (see :attr:`OnlinePlanarMap.planes`)."""
        if self._local is not None:
            return self._local.planes
        if self._sent == 0:
            return []
        state = self._sync()
        return state[2] if state is not None else self._local.planes

    def to_json(self) -> dict:
        """See :meth:`OnlinePlanarMap.to_json` (after every queued update)."""
        if self._local is None and self._sent == 0:
            return OnlinePlanarMap(self.config).to_json()
        if self._local is None:
            reply = self._request(("json",))
            if reply is not None:
                return reply
        return self._local.to_json()

    @property
    def in_process(self) -> bool:
        """True when the map runs in this process (the worker failed or never started)."""
        return self._local is not None

    def close(self) -> None:
        """End the worker (the map's state is kept here: reads still work)."""
        if self._local is None:
            if self._sent == 0:  # never fed: the empty map
                self._local = OnlinePlanarMap(self.config)
            else:
                reply = self._request(("snapshot",))
                if reply is not None:
                    self._local = pickle.loads(reply)
        self._stop()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self._stop()
        except Exception:  # noqa: BLE001
            pass

    # ------------------------------------------------------------------ internals
    def _start(self) -> None:
        here, there = Pipe(duplex=True)  # a socket pair
        env = dict(os.environ)
        # the worker's own BLAS: one thread (the EM's products are small, and the second
        # CPU is the point of the worker)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("OMP_NUM_THREADS", "1")
        # this package where this process found it (a source tree, not only an install)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get(
            "PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "lidar_registration.planes_worker",
                 str(there.fileno())], pass_fds=(there.fileno(),), stdin=subprocess.DEVNULL,
                env=env, close_fds=True)
        finally:
            there.close()
        self._conn = here
        here.send(self.config)
        self._outbox = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_loop, args=(here, self._outbox),
                                        daemon=True, name="planes-worker-sender")
        self._sender.start()

    def _send_loop(self, conn: Connection, outbox: queue.SimpleQueue) -> None:
        """The sender thread: wait for the worker's ready, then send what is queued (its
        socket writes release the GIL while the worker reads)."""
        try:
            kind, payload = conn.recv()
            if kind != "ready":
                raise RuntimeError(f"planar-map worker: {payload}")
        except Exception as exc:  # noqa: BLE001 - reported to the caller's thread
            self._send_error = f"did not start: {exc}"
            self._ready.set()
            return
        self._ready.set()
        while True:
            item = outbox.get()
            if item is None:
                return
            try:
                conn.send(item)
            except Exception as exc:  # noqa: BLE001 - reported to the caller's thread
                self._send_error = str(exc)
                return

    def _request(self, request: tuple) -> Any:
        """Send ``request`` and wait for its reply (None and in-process if it failed)."""
        try:
            if self._conn is None:
                self._start()
            self._outbox.put(request)
            self._ready.wait()  # the sender thread reads the worker's first message
            if self._send_error is not None:
                raise RuntimeError(self._send_error)
            kind, payload = self._conn.recv()
        except Exception as exc:  # noqa: BLE001 - the map goes on here
            self._fail(f"planar-map worker lost: {exc}")
            return None
        if kind == "error":
            self._fail(f"planar-map update failed in the worker: {payload}")
            return None
        return payload

    def _sync(self) -> tuple[int, int, list[Plane]] | None:
        if self._state is None or self._state[0] != self._sent:
            reply = self._request(("state",))
            if reply is None:
                return None
            self._state = (self._sent, *reply)
        return self._state

    def _take_snapshot(self) -> None:
        """Bound the batches kept for a fallback: the worker's map, pickled, instead."""
        reply = self._request(("snapshot",))
        if reply is not None:
            self._snapshot, self._history, self._history_bytes = reply, [], 0

    def _fail(self, reason: str) -> None:
        """Go on in this process: the last snapshot, then the batches sent since."""
        if self._local is not None:
            return
        self.error = reason
        LOG.error("%s: the planar map goes on in this process (%d batches replayed)",
                  reason, len(self._history))
        self._stop()
        local = pickle.loads(self._snapshot) if self._snapshot is not None \
            else OnlinePlanarMap(self.config)
        for batch in self._history:
            try:
                local.apply(batch)
            except Exception as exc:  # noqa: BLE001 - the failing update is dropped
                LOG.error("planar-map update dropped: %s", exc)
        self._local = local
        self._history, self._history_bytes = [], 0

    def _stop(self) -> None:
        if self._outbox is not None:
            self._outbox.put(None)
        if self._sender is not None and self._sender is not threading.current_thread():
            self._sender.join(timeout=5.0)
        self._outbox, self._sender = None, None
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _serve(conn: Connection) -> None:
    """The worker: apply the batches and answer the requests, in the order they come."""
    config = conn.recv()
    pmap = OnlinePlanarMap(config)
    conn.send(("ready", None))
    failed: str | None = None
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):
            return
        kind = item[0]
        if kind == "apply":
            if failed is None:
                try:
                    pmap.apply(item[1])
                except Exception as exc:  # noqa: BLE001 - reported on the next request
                    failed = f"{type(exc).__name__}: {exc}"
            continue
        if failed is not None:
            conn.send(("error", failed))
        elif kind == "state":
            conn.send(("ok", (pmap.steps, pmap.planes)))
        elif kind == "json":
            conn.send(("ok", pmap.to_json()))
        elif kind == "snapshot":
            conn.send(("ok", pickle.dumps(pmap, protocol=pickle.HIGHEST_PROTOCOL)))


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
