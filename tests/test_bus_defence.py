"""Defence on content: a flood of bad messages is logged once a minute per reason (and counted), and a garbage
weights message arriving after a valid one does not knock the valid one out."""

from __future__ import annotations

import logging
import queue
import threading

import numpy as np

from saavn_common.bus import wire
from saavn_common.telemetry import EvaluatorMetrics
from saavn_common.ratelimit import RateLimitedLog
from saavn_common.service import Inbox
from services.evaluator.service import Evaluator


def test_a_flood_of_one_reason_writes_one_line_per_period(caplog):
    log = logging.getLogger("test.flood")
    rl = RateLimitedLog(log, period_s=60.0)
    with caplog.at_level(logging.WARNING, logger="test.flood"):
        written = sum(rl.warning("malformed", "chunk rejected (%s)", "malformed") for _ in range(100_000))
        rl.warning("shape", "chunk rejected (%s)", "shape")
    assert written == 1
    assert [r.getMessage() for r in caplog.records] == ["chunk rejected (malformed)", "chunk rejected (shape)"]
    rl._last["malformed"] -= 61  # a minute later the next line says how many were not written
    with caplog.at_level(logging.WARNING, logger="test.flood"):
        assert rl.warning("malformed", "chunk rejected (%s)", "malformed")
    assert "99999 more like it" in caplog.records[-1].getMessage()


class _Bus:
    run_id = "defence"


def _evaluator() -> Evaluator:
    ev = Evaluator.__new__(Evaluator)  # only the weights-intake state
    ev.bus, ev.opts, ev.inbox = _Bus(), None, Inbox()
    ev.metrics, ev.warn = EvaluatorMetrics("defence", "evaluator-t"), RateLimitedLog(logging.getLogger("test"))
    ev._current, ev.last_version, ev._requests, ev._wake = None, None, queue.Queue(), threading.Event()
    ev.template = None  # before set-up: no networks yet
    return ev


def test_garbage_after_valid_weights_does_not_displace_them():
    ev = _evaluator()
    good = wire.Weights(run_id="defence", version=5, tensors={"agent": {"w": np.ones(3, np.float32)}}).encode()
    ev.on_weights("k", good)
    for junk in (b"\x00" * 64, good[:100], wire.Weights(run_id="other", version=99, tensors={}).encode()):
        ev.on_weights("k", junk)  # later arrivals: newest first, but none of them decodes for this run
    w = ev._take_pending()
    assert w is not None and w.version == 5
    rejected = {(s.labels["kind"], s.labels["reason"]): s.value
                for s in ev.metrics.messages_rejected.collect()[0].samples if s.name.endswith("_total")}
    assert rejected == {("weights", "malformed"): 2.0, ("weights", "run_id"): 1.0}


def test_a_flooding_source_cannot_crowd_a_worker_out_of_the_chunk_queue():
    from saavn_common.fairqueue import FairQueue

    q: FairQueue[str] = FairQueue(maxsize=8)
    for i in range(10_000):  # a flooder puts 10 000 items, a worker 10 chunks in between
        q.put("flood", f"junk{i}")
        if i % 1000 == 0:
            q.put("w1", f"chunk{i // 1000}")
    got = [q.get(0.1) for _ in range(8)]
    # half the queue stays the worker's, its newest chunks in order, served in turn with the flooder's
    assert [g for g in got if g.startswith("chunk")] == ["chunk6", "chunk7", "chunk8", "chunk9"]
    assert got[1::2] == ["chunk6", "chunk7", "chunk8", "chunk9"] or got[0::2] == ["chunk6", "chunk7", "chunk8",
                                                                                   "chunk9"]
    assert q.qsize() == 0 and q.get(0.01) is None
