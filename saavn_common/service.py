"""Plumbing every service main shares: logging, stop signals, instance ids, heartbeats, and the start-up wait for
the run's configuration and weights served by the learner (``config`` and ``weights/latest`` queryables)."""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from .bus import wire
from .bus.channels import RunBus
from .errors import UserError

log = logging.getLogger(__name__)


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def instance_id(role: str) -> str:
    """A unique, key-safe id for one service instance (host names can hold characters keys may not)."""
    return f"{role.replace('_', '-')}-{uuid.uuid4().hex[:10]}"


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT/SIGTERM (the main loop polls it and shuts down cleanly)."""
    stop = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop


class Heartbeater:
    """Puts a Heartbeat every ``period_s`` from a daemon thread; ``state()`` supplies its status fields (status,
    policy_version, epoch, steps, ..., counters: the keyword fields of ``wire.Heartbeat``)."""

    def __init__(self, bus: RunBus, role: str, iid: str, state: Callable[[], dict[str, Any]],
                 period_s: float = 1.0, metrics_port: int = 0) -> None:
        self.bus, self.role, self.id, self.state, self.period = bus, role, iid, state, period_s
        self.metrics_port = metrics_port
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{role}", daemon=True)
        self._thread.start()

    def beat(self) -> None:
        self.seq += 1
        try:
            self.bus.heartbeat(wire.Heartbeat(run_id=self.bus.run_id, role=self.role, id=self.id, seq=self.seq,
                                              pid=os.getpid(), host=socket.gethostname()[:255],
                                              metrics_port=self.metrics_port, **self.state()))
        except Exception as exc:  # a closing session: the next beat (or none) follows
            log.debug("heartbeat failed: %s", exc)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.beat()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * self.period + 1)


def wait_for(fetch: Callable[[float], bytes | None], what: str, stop: threading.Event, timeout_s: float | None,
             poll_s: float = 1.0, run_id: str = "") -> bytes | None:
    """Ask a queryable until it answers; None if ``stop`` is set first; UserError after ``timeout_s``."""
    t0 = time.monotonic()
    warned = False
    while not stop.is_set():
        data = fetch(poll_s)
        if data is not None:
            return data
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            raise UserError(f"run {run_id}: no {what} from the learner after {timeout_s:g} s (is the learner of this "
                            "run up?)")
        if not warned and time.monotonic() - t0 > 5:
            log.info("waiting for the learner to serve the %s ...", what)
            warned = True
        stop.wait(0.2)
    return None


def fetch_run_config(bus: RunBus, stop: threading.Event, timeout_s: float | None = None):
    """The run's ClusterConfig from the learner's ``config`` queryable (None if stopped while waiting)."""
    from .run_config import config_from_json

    data = wait_for(bus.fetch_config, "run configuration", stop, timeout_s, run_id=bus.run_id)
    if data is None:
        return None
    try:
        msg = wire.decode(data, wire.RunConfig, run_id=bus.run_id)
    except wire.WireError as exc:
        raise UserError(f"the learner's run configuration was refused: {exc}") from None
    return config_from_json(msg.config)


def check_data_root(root: str | os.PathLike) -> Path:
    """The ``--data-root`` of a service: it must exist (UserError with the command that makes one)."""
    path = Path(root)
    if not path.is_dir():
        raise UserError(f"--data-root {path} does not exist (create it with `saavn data make --preset tiny`)")
    return path


def decode_control(bus: RunBus, payload: bytes, role: str, iid: str) -> "wire.Control | None":
    """A well-formed Control for this run addressed to ``all``, ``role`` or this instance; else None (logged)."""
    try:
        ctl = wire.decode(payload, wire.Control, run_id=bus.run_id)
    except wire.WireError as exc:
        log.warning("control message refused: %s", exc)
        return None
    return ctl if ctl.addressed_to(role, iid) else None


def exit_on_user_error(body: Callable[[], int]) -> int:
    """Run a service main: a user mistake is one ``error:`` line on stderr and its exit code, never a traceback."""
    try:
        return body()
    except UserError as exc:
        log.error("%s", exc)
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except PermissionError as exc:
        print(f"error: {exc.filename or 'a file'}: permission denied", file=sys.stderr)
        return 2
