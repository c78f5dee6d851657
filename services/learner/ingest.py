"""Chunks from the bus to the update thread: a bounded queue filled by the zenoh callback (enqueue only, never
blocks: a full queue drops and counts), then decode + validation + policy-lag handling on the consumer side."""

from __future__ import annotations

import logging
import queue
from typing import Callable

from saavn_common.bus import wire
from saavn_common.bus.telemetry import LearnerMetrics

log = logging.getLogger("saavn.learner")


class ChunkIngest:
    """``on_payload`` is the bus callback; ``next_chunk(version)`` returns the next acceptable chunk or None."""

    def __init__(self, spec: wire.ChunkSpec, run_id: str, metrics: LearnerMetrics, maxsize: int, max_lag: int,
                 stale: str, correct: Callable[[wire.TrajectoryChunk], wire.TrajectoryChunk] | None = None) -> None:
        self.spec, self.run_id, self.m = spec, run_id, metrics
        self.q: queue.Queue[bytes] = queue.Queue(maxsize=maxsize)
        self.max_lag, self.stale, self.correct = max_lag, stale, correct
        self.rejected: dict[str, int] = {}
        self.stale_counts = {"dropped": 0, "corrected": 0, "other_epoch": 0}
        self.dropped = 0
        metrics.queue_depth.set_function(self.q.qsize)

    def on_payload(self, _key: str, payload: bytes) -> None:
        self.m.chunks_received.inc()
        try:
            self.q.put_nowait(payload)
        except queue.Full:
            self.dropped += 1
            self.m.queue_dropped.inc()

    def accept(self, payload: bytes, version: int, epoch: int = 0) -> tuple[wire.TrajectoryChunk, int] | None:
        """Decode against the run's spec and apply the lag policy → (chunk, lag) or None (counted). A chunk
        sampled by another learner epoch (a previous life of this learner) is dropped as stale: its version
        numbers name weights this learner may never have had."""
        try:
            c = wire.decode(payload, wire.TrajectoryChunk, spec=self.spec, run_id=self.run_id)
        except wire.WireError as exc:
            self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
            self.m.chunks_rejected.labels(reason=exc.reason).inc()
            log.warning("chunk rejected (%s): %s", exc.reason, exc.detail)
            return None
        if c.policy_epoch != epoch:
            self.stale_counts["other_epoch"] += 1
            self.m.stale_chunks.labels(action="other_epoch").inc()
            return None
        lag = version - c.policy_version
        if lag < 0 or lag > self.max_lag:
            # lag < 0: sampled by a version this learner never had (a learner restarted from an older checkpoint)
            if self.stale == "correct" and lag > 0 and self.correct is not None:
                c = self.correct(c)
                self.stale_counts["corrected"] += 1
                self.m.stale_chunks.labels(action="corrected").inc()
            else:
                self.stale_counts["dropped"] += 1
                self.m.stale_chunks.labels(action="dropped").inc()
                return None
        self.m.policy_lag.observe(max(lag, 0))
        self.m.steps_received.inc(c.steps)
        return c, lag

    def next_chunk(self, version: int, timeout_s: float, epoch: int = 0) -> tuple[wire.TrajectoryChunk, int] | None:
        try:
            payload = self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None
        return self.accept(payload, version, epoch)
