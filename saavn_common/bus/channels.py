"""Run-scoped publish/subscribe/query over one zenoh session: keys, patterns and quality of service come from the
routes each message class declares (``wire.py`` ``ROUTES``, ``keys.py``); bytes from ``wire.py``.

Quality of service (the ``qos`` names of a route), and why:
* ``bulk`` (chunks) and ``bulk_high`` (weights): reliable, ``CongestionControl.BLOCK``. Dropping a multi-MB chunk
  wastes a worker's 150 steps; blocking is short because the learner's callback only enqueues. BLOCK is *not*
  backpressure: zenoh closes a transport that stays blocked for ~5 s (``wait_before_close``), so a stalled consumer
  must drop on its own side (the learner's bounded queue counts those drops).
* ``lossy`` (heartbeats): ``DROP`` -- the next one comes in a second.
* ``interactive_low`` / ``interactive_high`` (eval results, control): small, ``BLOCK`` with interactive priority so
  they overtake bulk data.

Subscriber callbacks run on zenoh's threads: they receive raw payload bytes and must return quickly.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

import zenoh

from . import keys
from .keys import TOKENS, Route
from .shm import ShmStager
from .wire import (Control, EvalResult, Heartbeat, JoinRequest, Message, RunConfig, TrajectoryChunk, Weights,
                   encode)

log = logging.getLogger(__name__)

Payload = Callable[[str, bytes], None]  # (key expression, payload bytes)
_B = zenoh.CongestionControl.BLOCK
QOS: dict[str, dict] = {   # route qos name -> zenoh put options
    "bulk": dict(priority=zenoh.Priority.DATA, congestion_control=_B, reliability=zenoh.Reliability.RELIABLE),
    "bulk_high": dict(priority=zenoh.Priority.DATA_HIGH, congestion_control=_B),
    "lossy": dict(congestion_control=zenoh.CongestionControl.DROP),
    "interactive_low": dict(priority=zenoh.Priority.INTERACTIVE_LOW, congestion_control=_B),
    "interactive_high": dict(priority=zenoh.Priority.INTERACTIVE_HIGH, congestion_control=_B),
}
CHUNKS, = TrajectoryChunk.ROUTES
WEIGHTS, WEIGHTS_LATEST = Weights.ROUTES
HEARTBEATS, = Heartbeat.ROUTES
EVAL, = EvalResult.ROUTES
CONTROL, = Control.ROUTES
CONFIG, = RunConfig.ROUTES
JOIN, = JoinRequest.ROUTES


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

    def _keep(self, entity):
        with self._lock:
            self._declared.append(entity)
        return entity

    # ---------------------------------------------------------------- any routed message
    def put(self, msg: Message, route: Route | None = None, payload: bytes | None = None) -> bytes:
        """Encode (unless ``payload`` is given) and put ``msg`` on its route (default: its class's first) with the
        route's quality of service; returns the bytes."""
        route = route or type(msg).ROUTES[0]
        data = payload if payload is not None else encode(msg)
        self.session.put(route.key_for(self.run_id, msg), data, **QOS[route.qos])
        return data

    def subscribe(self, route: Route, callback: Payload) -> zenoh.Subscriber:
        """``callback(key, payload)`` for every message on ``route`` (its subscription pattern)."""
        return self._keep(self.session.declare_subscriber(route.pattern(self.run_id), _raw(callback)))

    def serve(self, route: Route, answer: Callable[[bytes], bytes | None]) -> zenoh.Queryable:
        """Answer ``get`` on a query route: ``answer(query payload)`` -> reply bytes, or None for no reply (the
        asker times out). Replies go to the asker only."""
        key = route.key_for(self.run_id)

        def on_query(query: zenoh.Query) -> None:
            data = answer(query.payload.to_bytes() if query.payload is not None else b"")
            if data is not None:
                query.reply(key, data)
        return self._keep(self.session.declare_queryable(key, on_query, complete=True))

    def ask(self, route: Route, payload: bytes | None = None, timeout_s: float = 2.0) -> bytes | None:
        """The first answer to a ``get`` on a query route, or None if nobody answered."""
        for reply in self.session.get(route.key_for(self.run_id), payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    # ---------------------------------------------------------------- chunks
    def chunk_publisher(self, worker_id: str) -> "ChunkPublisher":
        pub = self.session.declare_publisher(CHUNKS.key_for(self.run_id, worker_id=worker_id), **QOS[CHUNKS.qos])
        return ChunkPublisher(self._keep(pub))

    def subscribe_chunks(self, callback: Payload) -> zenoh.Subscriber:
        return self.subscribe(CHUNKS, callback)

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
        self.session.put(WEIGHTS.key_for(self.run_id), payload, **QOS[WEIGHTS.qos])
        return data

    def serve_latest_weights(self, latest: Callable[[], bytes | None] | None = None) -> zenoh.Queryable:
        """Answer ``get`` on ``weights/latest`` with ``latest()`` (default: the last ``publish_weights``)."""
        source = latest or (lambda: self._latest_weights)
        # no reply when nothing is published yet: the getter times out and waits for the first put
        return self.serve(WEIGHTS_LATEST, lambda _payload: source())

    def fetch_latest_weights(self, timeout_s: float = 2.0) -> bytes | None:
        """What the learner serves right now (a late joiner's start), or None if nobody answered."""
        return self.ask(WEIGHTS_LATEST, timeout_s=timeout_s)

    # ---------------------------------------------------------------- run configuration
    def serve_config(self, config: RunConfig | bytes) -> zenoh.Queryable:
        """Answer ``get`` on ``config`` with the run's configuration (the learner, once, at start)."""
        data = config if isinstance(config, bytes) else encode(config)
        return self.serve(CONFIG, lambda _payload: data)

    def fetch_config(self, timeout_s: float = 2.0) -> bytes | None:
        """The run's RunConfig bytes from the learner, or None if nobody answered (yet)."""
        return self.ask(CONFIG, timeout_s=timeout_s)

    # ---------------------------------------------------------------- worker lives
    def serve_join(self, grant: Callable[[bytes], bytes | None]) -> zenoh.Queryable:
        """Answer ``get`` on ``join`` (the learner): ``grant(request payload)`` → the JoinGrant bytes, or None to
        give no reply (a request that does not decode). The reply goes to the asker only."""
        return self.serve(JOIN, grant)

    def request_join(self, request: JoinRequest, timeout_s: float = 2.0) -> bytes | None:
        """A worker's JoinRequest → the learner's JoinGrant bytes, or None if nobody answered."""
        return self.ask(JOIN, encode(request), timeout_s)

    def subscribe_weights(self, callback: Payload) -> zenoh.Subscriber:
        return self.subscribe(WEIGHTS, callback)

    # ---------------------------------------------------------------- heartbeats / eval / control
    def heartbeat(self, hb: Heartbeat) -> None:
        self.put(hb)

    def subscribe_heartbeats(self, callback: Payload) -> zenoh.Subscriber:
        return self.subscribe(HEARTBEATS, callback)

    # ---------------------------------------------------------------- membership (zenoh liveliness)
    def declare_alive(self, role: str, instance_id: str) -> object:
        """This instance's liveliness token: zenoh withdraws it when the session ends, also by kill -9 or a cut
        link (the router sees the transport close), so watchers learn of a loss at once, not after a timeout."""
        key = TOKENS.key_for(self.run_id, role=role, id=instance_id)
        return self._keep(self.session.liveliness().declare_token(key))

    def watch_alive(self, role: str, callback: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """``callback(instance_id, alive)`` for every token of ``role``: the ones present now (history), then
        each arrival (True) and withdrawal (False)."""
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(keys.last_chunk(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed for %s", sample.key_expr)
        return self._keep(self.session.liveliness().declare_subscriber(TOKENS.pattern(self.run_id, role=role),
                                                                       on_sample, history=True))

    def publish_eval(self, result: EvalResult) -> None:
        self.put(result)

    def subscribe_eval(self, callback: Payload) -> zenoh.Subscriber:
        return self.subscribe(EVAL, callback)

    def send_control(self, ctl: Control) -> None:
        self.put(ctl)

    def subscribe_control(self, callback: Payload) -> zenoh.Subscriber:
        return self.subscribe(CONTROL, callback)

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
