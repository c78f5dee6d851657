"""``saavn tail``: what an operator may hear on a run's bus, one JSON line a message (zenoh's ``z_sub`` for saavn).

It subscribes, as the ``operator`` certificate, to every pub/sub route that role hears (``wire.py`` ``ROUTES``), so a
message added with an operator in its route shows up here without a change to this file. Arrays are summarised
(dtype, shape); a payload that fails validation is printed with its rejection reason, never trusted.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from typing import Any

import numpy as np

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.keys import Route
from saavn_common.bus.session import add_bus_args, bus_config_from_args, open_session

ROLE = "operator"


def heard() -> list[tuple[str, Route]]:
    """(message type, route) of every pub/sub route the operator role hears."""
    return [(cls.TYPE, r) for cls in wire.MESSAGE_TYPES.values() for r in cls.ROUTES
            if ROLE in r.hear and r.qos != "query"]


def summarise(value: Any, depth: int = 0) -> Any:
    """A message map made printable: arrays as their dtype and shape, long lists cut to their first items."""
    if isinstance(value, np.ndarray):
        return {"dtype": str(value.dtype), "shape": list(value.shape)}
    if isinstance(value, dict):
        return {str(k): summarise(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [summarise(v, depth + 1) for v in value[:3]]
        return items + [f"... {len(value) - 3} more"] if len(value) > 3 else items
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(value)} bytes>"
    return value


def line(key: str, payload: bytes, run_id: str) -> str:
    try:
        msg = wire.decode(payload, run_id=run_id)
    except wire.WireError as exc:
        return json.dumps({"key": key, "rejected": exc.reason, "detail": exc.detail[:200]})
    return json.dumps({"key": key, "type": msg.TYPE, **summarise(msg.to_wire())}, default=str)


def run(args: argparse.Namespace) -> int:
    known = sorted({tag for tag, _ in heard()})
    bad = [t for t in args.type or [] if t not in known]
    if bad:
        print(f"saavn tail: unknown message type {bad[0]!r} (an operator hears: {', '.join(known)})", file=sys.stderr)
        return 2
    session = open_session(bus_config_from_args(args))
    bus = RunBus(session, args.run_id)
    got: "queue.Queue[tuple[str, bytes]]" = queue.Queue()
    for tag, route in heard():
        if not args.type or tag in args.type:
            bus.subscribe(route, lambda key, payload: got.put((key, payload)))
    deadline = time.monotonic() + args.seconds if args.seconds else None
    shown = 0
    try:
        while args.count is None or shown < args.count:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            try:
                key, payload = got.get(timeout=min(left, 0.5) if left is not None else 0.5)
            except queue.Empty:
                continue
            print(line(key, payload, bus.run_id), flush=True)
            shown += 1
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
        session.close()
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("tail", help="print a run's bus traffic an operator may see (heartbeats, eval "
                                           "results, ...), one JSON line a message",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--run-id", required=True, help="the run (bus key prefix saavn/<run_id>/)")
    p.add_argument("--type", action="append", default=None, metavar="TYPE",
                   help="only messages of this type (heartbeat, eval, ...); repeatable")
    p.add_argument("--count", type=int, default=None, help="exit after this many messages")
    p.add_argument("--seconds", type=float, default=None, help="exit after this many seconds")
    add_bus_args(p, role=ROLE)
    p.set_defaults(func=run)
