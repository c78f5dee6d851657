"""--exit-when-done (set in deploy/docker-compose.yml): a sim worker and the evaluator stop, exit 0, once the
learner's heartbeat says the run reached its --steps; without the flag they ignore it (``saavn up`` stops them
itself and still asks the evaluator for a final test-split evaluation)."""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path
from types import SimpleNamespace

from saavn_common.bus import wire
from saavn_common.telemetry import EvaluatorMetrics
from saavn_common.ratelimit import RateLimitedLog
from saavn_common.service import Inbox
from services.evaluator.service import Evaluator
from services.sim_worker.options import WorkerOptions
from services.sim_worker.worker import SimWorker

RUN = "donetest"


class FakeBus:
    run_id = RUN

    def __init__(self) -> None:
        self.subs: dict[str, object] = {}

    def heartbeat(self, hb) -> None:
        pass

    def subscribe_control(self, cb) -> None:
        self.subs["control"] = cb

    def subscribe_heartbeats(self, cb) -> None:
        self.subs["heartbeats"] = cb


def beat(role: str, done: bool | None, version: int = 7, run_id: str = RUN) -> bytes:
    return wire.encode(wire.Heartbeat(run_id=run_id, role=role, id=role, seq=1, policy_version=version,
                                      done=bool(done)))


def make_worker(exit_when_done: bool) -> tuple[SimWorker, FakeBus]:
    bus = FakeBus()
    w = SimWorker(bus, WorkerOptions(run_id=RUN, id="sim-worker-t", data_root=Path("."),
                                     exit_when_done=exit_when_done), threading.Event())
    return w, bus


def test_worker_stops_when_the_learner_is_done():
    w, bus = make_worker(True)
    try:
        on = bus.subs["heartbeats"]
        for payload in (beat("learner", False), beat("learner", None), beat("sim_worker", True),
                        beat("learner", True, run_id="other"), b"not msgpack"):
            on("k", payload)
            assert not w.stop.is_set()
        on("k", beat("learner", True))
        assert w.stop.is_set()
    finally:
        w.close()


def test_worker_without_the_flag_does_not_listen():
    w, bus = make_worker(False)
    try:
        assert "heartbeats" not in bus.subs
    finally:
        w.close()


def bare_evaluator(current: int | None, last: int | None) -> Evaluator:
    """An Evaluator without data or nets: just the state the work loop and the heartbeat handler touch."""
    ev = Evaluator.__new__(Evaluator)
    ev.bus = FakeBus()
    ev.opts = SimpleNamespace(every=1)
    ev.stop, ev._wake, ev._lock = threading.Event(), threading.Event(), threading.Lock()
    ev.inbox, ev._requests = Inbox(), queue.Queue()
    ev.metrics, ev.warn = EvaluatorMetrics(RUN, "evaluator-t"), RateLimitedLog(logging.getLogger("test"))
    ev._current = None if current is None else SimpleNamespace(version=current)
    ev.last_version = last
    ev.final_version, ev._final_t = None, 0.0
    return ev


def test_evaluator_stops_after_the_last_version_is_evaluated():
    ev = bare_evaluator(current=7, last=7)   # v7 arrived and was evaluated
    ev.on_heartbeat("k", beat("learner", False))
    assert ev.final_version is None and not ev.finished()
    ev.on_heartbeat("k", beat("learner", True, version=7))
    assert ev.final_version == 7 and ev.finished()
    loop = threading.Thread(target=ev.work_loop, daemon=True)
    loop.start()
    loop.join(timeout=10)
    assert not loop.is_alive() and ev.stop.is_set()


def test_evaluator_waits_for_the_last_version():
    ev = bare_evaluator(current=6, last=6)   # the learner's final v8 has not arrived yet
    ev.on_heartbeat("k", beat("learner", True, version=8))
    assert not ev.finished()
    ev._current = SimpleNamespace(version=8)
    assert ev.finished()
    ev2 = bare_evaluator(current=None, last=None)   # nothing ever arrives: give up after a minute
    ev2.on_heartbeat("k", beat("learner", True, version=3))
    assert not ev2.finished()
    ev2._final_t = time.monotonic() - 61
    assert ev2.finished()
