"""Run-scoped publish/subscribe/query helpers over one zenoh session (keys from keys.py, bytes from wire.py).

Quality of service, and why:
* chunks and weights: reliable, ``CongestionControl.BLOCK``. Dropping a multi-MB chunk wastes a worker's 150
  steps; blocking is short because the learner's callback only enqueues. BLOCK is *not* backpressure: zenoh closes
  a transport that stays blocked for ~5 s (``wait_before_close``), so a stalled consumer must drop on its own side
  (the learner's bounded queue counts those drops).
* heartbeats: ``DROP`` -- the next one comes in a second.
* control and eval results: small, ``BLOCK`` with interactive priority so they overtake bulk data.

Subscriber callbacks run on zenoh's threads: they receive raw payload bytes and must return quickly.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

import zenoh

from . import keys
from .shm import ShmStager
from .wire import Control, EvalResult, Heartbeat, JoinRequest, RunConfig, TrajectoryChunk, Weights, encode

log = logging.getLogger(__name__)

Payload = Callable[[str, bytes], None]  # (key expression, payload bytes)


def _raw(callback: Payload) -> Callable[[zenoh.Sample], None]:
    def on_sample(sample: zenoh.Sample) -> None:
        try:
            callback(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # an exception escaping into zenoh's thread would only be printed; log it with context
            log.exception("bus callback failed for %s", sample.key_expr)
    return on_sample


class RunBus:
    """All traffic of one run over one session. ``close()`` undeclares everything it declared."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self.session = session
        self.run_id = keys.check_id(run_id, "run id")
        self._declared: list = []
        self._lock = threading.Lock()
        self._latest_weights: bytes | None = None
        self._bulk = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)

    def _keep(self, entity):
        with self._lock:
            self._declared.append(entity)
        return entity

    # ---------------------------------------------------------------- chunks
    def chunk_publisher(self, worker_id: str) -> "ChunkPublisher":
        pub = self.session.declare_publisher(keys.chunks(self.run_id, worker_id), priority=zenoh.Priority.DATA,
                                             **self._bulk)
        return ChunkPublisher(self._keep(pub))

    def subscribe_chunks(self, callback: Payload) -> zenoh.Subscriber:
        return self._keep(self.session.declare_subscriber(keys.chunks_all(self.run_id), _raw(callback)))

    # ---------------------------------------------------------------- weights
    def publish_weights(self, weights: Weights | bytes, shm: bool = True) -> bytes:
        """Broadcast a version and remember it for the ``weights/latest`` queryable. ``shm``: stage the message
        in a shared-memory pool (shm.py) that same-host subscribers map; off, or where that cannot work, the
        bytes go over the link as before."""
        data = weights if isinstance(weights, bytes) else encode(weights)
        with self._lock:
            self._latest_weights = data
            stager = self.__dict__.setdefault("_weights_shm", ShmStager())  # created on the first broadcast
        payload = stager.stage(data) if shm else data
        self.session.put(keys.weights(self.run_id), payload, priority=zenoh.Priority.DATA_HIGH,
                         congestion_control=zenoh.CongestionControl.BLOCK)
        return data

    def serve_latest_weights(self, latest: Callable[[], bytes | None] | None = None) -> zenoh.Queryable:
        """Answer ``get`` on ``weights/latest`` with ``latest()`` (default: the last ``publish_weights``)."""
        source = latest or (lambda: self._latest_weights)
        key = keys.weights_latest(self.run_id)

        def on_query(query: zenoh.Query) -> None:
            data = source()
            if data is not None:
                query.reply(key, data)
            # no reply when nothing is published yet: the getter times out and waits for the first put
        return self._keep(self.session.declare_queryable(key, on_query, complete=True))

    def fetch_latest_weights(self, timeout_s: float = 2.0) -> bytes | None:
        """What the learner serves right now (a late joiner's start), or None if nobody answered."""
        return self._fetch(keys.weights_latest(self.run_id), timeout_s)

    def _fetch(self, key: str, timeout_s: float) -> bytes | None:
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    # ---------------------------------------------------------------- run configuration
    def serve_config(self, config: RunConfig | bytes) -> zenoh.Queryable:
        """Answer ``get`` on ``config`` with the run's configuration (the learner, once, at start)."""
        data = config if isinstance(config, bytes) else encode(config)
        key = keys.config(self.run_id)
        return self._keep(self.session.declare_queryable(key, lambda q: q.reply(key, data), complete=True))

    def fetch_config(self, timeout_s: float = 2.0) -> bytes | None:
        """The run's RunConfig bytes from the learner, or None if nobody answered (yet)."""
        return self._fetch(keys.config(self.run_id), timeout_s)

    # ---------------------------------------------------------------- worker lives
    def serve_join(self, grant: Callable[[bytes], bytes | None]) -> zenoh.Queryable:
        """Answer ``get`` on ``join`` (the learner): ``grant(request payload)`` → the JoinGrant bytes, or None to
        give no reply (a request that does not decode). The reply goes to the asker only."""
        key = keys.join(self.run_id)

        def on_query(query: zenoh.Query) -> None:
            data = grant(query.payload.to_bytes() if query.payload is not None else b"")
            if data is not None:
                query.reply(key, data)
        return self._keep(self.session.declare_queryable(key, on_query, complete=True))

    def request_join(self, request: JoinRequest, timeout_s: float = 2.0) -> bytes | None:
        """A worker's JoinRequest → the learner's JoinGrant bytes, or None if nobody answered."""
        for reply in self.session.get(keys.join(self.run_id), payload=encode(request), timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def subscribe_weights(self, callback: Payload) -> zenoh.Subscriber:
        return self._keep(self.session.declare_subscriber(keys.weights(self.run_id), _raw(callback)))

    # ---------------------------------------------------------------- heartbeats / eval / control
    def heartbeat(self, hb: Heartbeat) -> None:
        self.session.put(keys.heartbeat(self.run_id, hb.role, hb.id), encode(hb),
                         congestion_control=zenoh.CongestionControl.DROP)

    def subscribe_heartbeats(self, callback: Payload) -> zenoh.Subscriber:
        return self._keep(self.session.declare_subscriber(keys.heartbeat_all(self.run_id), _raw(callback)))

    # ---------------------------------------------------------------- membership (zenoh liveliness)
    def declare_alive(self, role: str, instance_id: str) -> object:
        """This instance's liveliness token: zenoh withdraws it when the session ends, also by kill -9 or a cut
        link (the router sees the transport close), so watchers learn of a loss at once, not after a timeout."""
        return self._keep(self.session.liveliness().declare_token(keys.alive(self.run_id, role, instance_id)))

    def watch_alive(self, role: str, callback: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """``callback(instance_id, alive)`` for every token of ``role``: the ones present now (history), then
        each arrival (True) and withdrawal (False)."""
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(keys.last_chunk(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed for %s", sample.key_expr)
        return self._keep(self.session.liveliness().declare_subscriber(keys.alive_of(self.run_id, role), on_sample,
                                                                       history=True))

    def publish_eval(self, result: EvalResult) -> None:
        self.session.put(keys.eval_result(self.run_id, result.env), encode(result),
                         priority=zenoh.Priority.INTERACTIVE_LOW, congestion_control=zenoh.CongestionControl.BLOCK)

    def subscribe_eval(self, callback: Payload) -> zenoh.Subscriber:
        return self._keep(self.session.declare_subscriber(keys.eval_all(self.run_id), _raw(callback)))

    def send_control(self, ctl: Control) -> None:
        self.session.put(keys.control(self.run_id, ctl.target), encode(ctl),
                         priority=zenoh.Priority.INTERACTIVE_HIGH, congestion_control=zenoh.CongestionControl.BLOCK)

    def subscribe_control(self, callback: Payload) -> zenoh.Subscriber:
        return self._keep(self.session.declare_subscriber(keys.control_all(self.run_id), _raw(callback)))

    def close(self) -> None:
        with self._lock:
            declared, self._declared = self._declared, []
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as exc:  # already closed with the session
                log.debug("undeclare: %s", exc)


class ChunkPublisher:
    def __init__(self, publisher: zenoh.Publisher) -> None:
        self.publisher = publisher

    def put(self, chunk: TrajectoryChunk | bytes) -> int:
        """Encode (unless given bytes) and publish; returns the payload size in bytes."""
        data = chunk if isinstance(chunk, bytes) else encode(chunk)
        self.publisher.put(data)
        return len(data)
