"""A bus observer for multi-host tests: prints every heartbeat and eval result of a run, one line each.

    python tests/bus_watch.py ENDPOINT RUN_ID      # until SIGTERM/SIGINT

Lines: ``READY``, ``HB <role> <id> <status> <policy_version> <counters as JSON>``,
``EVAL <env> <split> <policy_version>``. Shared memory is off (namespaces share /dev/shm; the point is the link).
"""

from __future__ import annotations

import json
import signal
import sys
import threading

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.session import BusConfig, open_session

_lock = threading.Lock()


def out(*parts: object) -> None:
    with _lock:  # zenoh delivers on several threads: keep lines whole
        print(*parts, flush=True)


def main(endpoint: str, run_id: str) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(BusConfig(connect=[endpoint], connect_timeout_s=10, shared_memory=False))
    bus = RunBus(session, run_id)

    def on_heartbeat(_key: str, payload: bytes) -> None:
        hb = wire.decode(payload, wire.Heartbeat, run_id=run_id)
        typed = {k: getattr(hb, k) for k in ("steps", "steps_target", "done", "epoch", "lag")}
        out("HB", hb.role, hb.id, hb.status, hb.policy_version, json.dumps({**hb.counters, **typed}, sort_keys=True))

    def on_eval(_key: str, payload: bytes) -> None:
        res = wire.decode(payload, wire.EvalResult, run_id=run_id)
        out("EVAL", res.env, res.split, res.policy_version)

    bus.subscribe_heartbeats(on_heartbeat)
    bus.subscribe_eval(on_eval)
    out("READY")
    while not stop.wait(0.2):
        pass
    bus.close()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
