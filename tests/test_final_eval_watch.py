"""`saavn up`'s wait for the final evaluation always ends (issue 22): it is tracked by a request id that a live
evaluator's heartbeat reports as served — not by the first evaluator heartbeat ever seen (a kill -9'd instance's,
kept forever before) — and goes again to every evaluator instance that appears while waiting (a restarted one)."""

import threading
import time

from saavn_common.bus import wire
from services.app.cluster_watch import BusWatch


class StubBus:
    run_id = "r1"

    def __init__(self) -> None:
        self.sent: list[wire.Control] = []
        self.hb = None

    def subscribe_heartbeats(self, cb):
        self.hb = cb

    def subscribe_eval(self, cb):
        pass

    def send_control(self, ctl: wire.Control) -> None:
        self.sent.append(ctl)

    def beat(self, iid: str, status: str = "running", served: str = "") -> None:
        self.hb("k", wire.encode(wire.Heartbeat(run_id="r1", role="evaluator", id=iid, seq=1, status=status,
                                                served=served)))


def test_a_dead_evaluators_heartbeat_does_not_answer_and_a_restarted_one_gets_the_request():
    bus = StubBus()
    watch = BusWatch(bus, workers=1, steps=1)
    bus.beat("evaluator-dead", status="running")  # the kill -9'd instance: one heartbeat, then silence
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(ok=watch.final_evaluation("test", 2, 30.0, lambda: True)))
    t.start()
    time.sleep(1.5)
    assert len(bus.sent) == 1 and t.is_alive()     # sent once; the dead instance's heartbeat is no answer
    bus.beat("evaluator-new", status="evaluating")  # a restarted evaluator appears
    time.sleep(1.2)
    assert len(bus.sent) == 2 and len({c.request for c in bus.sent}) == 1  # re-sent to it, same request id
    request = bus.sent[0].request
    bus.beat("evaluator-new", served="some-other-request")
    time.sleep(1.0)
    assert t.is_alive()                            # another request's completion does not count
    bus.beat("evaluator-new", served=request)
    t.join(5)
    assert result == {"ok": True}


def test_heartbeats_of_dead_instances_are_pruned():
    bus = StubBus()
    watch = BusWatch(bus, workers=1, steps=1)
    bus.beat("old")
    key = ("evaluator", "old")
    hb, _ = watch.heartbeats[key]
    watch.heartbeats[key] = (hb, time.monotonic() - 3600)
    bus.beat("new")
    assert key not in watch.heartbeats and ("evaluator", "new") in watch.heartbeats
