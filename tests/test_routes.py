"""The routes declared on the message classes are the bus's one table: access list, keys, limits and QoS follow."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import pytest

from saavn_common.bus import acl, wire
from saavn_common.bus.channels import QOS, RunBus
from saavn_common.bus.session import BusConfig, open_session
from saavn_common.bus.keys import QOS as QOS_NAMES
from saavn_common.bus.keys import TOKENS, Route, key_table, policy
from saavn_common.errors import ConfigError

# The access list as it stood when it was a hand-written table (acl.py before the routes): derived from the routes of
# the messages it covered, it must grant exactly this, column for column (messages added since add their own keys).
SHIPPED = {
    "learner": {"put": {"weights", "heartbeat/learner/*"}, "announce": {"weights", "heartbeat/**"},
                "subscribe": {"chunks/*", "heartbeat/**", "control/*"},
                "receive": {"chunks/*", "heartbeat/**", "control/*"}, "serve": {"config", "weights/latest", "join"},
                "ask": set(), "token": {"alive/learner/*"}, "watch": {"alive/sim_worker/*"}},
    "sim_worker": {"put": {"chunks/*", "heartbeat/sim_worker/*"}, "announce": {"chunks/*", "heartbeat/**"},
                   "subscribe": {"weights", "heartbeat/**", "control/*"},
                   "receive": {"weights", "heartbeat/learner/*", "control/*"}, "serve": set(),
                   "ask": {"config", "weights/latest", "join"}, "token": {"alive/sim_worker/*"}},
    "evaluator": {"put": {"eval/*", "heartbeat/evaluator/*"}, "announce": {"eval/*", "heartbeat/**"},
                  "subscribe": {"weights", "heartbeat/**", "control/*"},
                  "receive": {"weights", "heartbeat/learner/*", "control/*"}, "serve": set(),
                  "ask": {"config", "weights/latest"}, "token": {"alive/evaluator/*"}},
    "operator": {"put": {"control/*"}, "announce": {"control/*"}, "subscribe": {"heartbeat/**", "eval/*"},
                 "receive": {"heartbeat/**", "eval/*"}, "serve": set(), "ask": {"config", "weights/latest"}},
}


HAND_WRITTEN = {"chunk", "weights", "heartbeat", "eval", "control", "run_config", "join", "join_grant"}


def test_access_list_derived_from_routes_grants_exactly_the_hand_written_rules_for_their_messages():
    old = [r for c in wire.MESSAGE_TYPES.values() if c.TYPE in HAND_WRITTEN for r in c.ROUTES]
    got = {role: {col: set(keys_) for col, keys_ in cols.items()} for role, cols in policy(old).items()}
    assert got == SHIPPED
    # and the router's list is that derivation over every message there is now
    assert acl.POLICY == policy(wire.ROUTES)


def test_every_route_has_a_qos_the_bus_maps_and_a_row_in_the_key_table():
    table = key_table(wire.MESSAGE_TYPES)
    for r in wire.ROUTES:
        assert r.qos == "query" or r.qos in QOS, r
        assert f"| `{r.key}` |" in table
    assert set(QOS) | {"query"} == set(QOS_NAMES)


def test_keys_fill_the_message_id_fields_and_refuse_ids_that_widen_a_subscription():
    hb = wire.Heartbeat(run_id="r1", role="sim_worker", id="w-3", seq=0)
    [route] = wire.Heartbeat.ROUTES
    assert route.key_for("r1", hb) == "saavn/r1/heartbeat/sim_worker/w-3"
    assert route.pattern("r1") == "saavn/r1/heartbeat/**"
    assert TOKENS.pattern("r1", role="sim_worker") == "saavn/r1/alive/sim_worker/*"
    with pytest.raises(ConfigError):
        route.key_for("r1", role="sim_worker", id="*")
    with pytest.raises(ConfigError):
        wire.EvalResult.ROUTES[0].key_for("r1", env="a/b")


def test_a_new_message_is_one_class_its_route_grants_it_at_the_router():
    @dataclass(eq=False)
    class Note(wire.Message):
        TYPE: ClassVar[str] = "note"
        LIMIT: ClassVar[int] = 1 << 10
        ROUTES: ClassVar[tuple[Route, ...]] = (Route("note/{topic}", "interactive_low", send=("learner",),
                                                     hear=("operator",)),)
        topic: str = "x"

        def to_wire(self) -> dict:
            return {"topic": self.topic}

        @classmethod
        def from_wire(cls, obj: dict, ctx: wire.Expect) -> "Note":
            return cls(topic=obj["topic"])

    grants = policy(wire.ROUTES + list(Note.ROUTES))
    assert "note/*" in grants["learner"]["put"] and "note/*" in grants["learner"]["announce"]
    assert "note/*" in grants["operator"]["subscribe"] and "note/*" in grants["operator"]["receive"]
    assert all("note/*" not in v for role in ("sim_worker", "evaluator") for v in grants[role].values())
    assert Note.ROUTES[0].key_for("run", Note(topic="ckpt")) == "saavn/run/note/ckpt"
    with pytest.raises(wire.WireError, match="too_large"):
        wire.encode(Note(topic="y" * 2000))


def test_a_route_with_an_unknown_role_or_qos_is_refused_at_import():
    with pytest.raises(ValueError, match="unknown roles"):
        Route("x", "lossy", send=("learnr",), hear=())
    with pytest.raises(ValueError, match="qos"):
        Route("x", "fast", send=(), hear=())


def test_run_bus_puts_a_message_on_its_route_and_subscribers_of_the_route_get_it():
    session = open_session(BusConfig(mode="peer", insecure=True))   # one local peer: no router, no network
    try:
        bus = RunBus(session, "r1")
        got: list[tuple[str, bytes]] = []
        bus.subscribe(wire.Control.ROUTES[0], lambda key, payload: got.append((key, payload)))
        sent = bus.put(wire.Control(run_id="r1", command="stop", target="learner"))
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got == [("saavn/r1/control/learner", sent)]
        assert wire.decode(got[0][1], wire.Control).target == "learner"
        bus.close()
    finally:
        session.close()
