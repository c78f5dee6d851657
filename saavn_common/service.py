"""The one skeleton of every service (sim worker, learner, evaluator) and the plumbing its main shares.

:class:`Service` is the shape each one has: ``setup()`` (the start-up wait for the run's configuration and weights
served by the learner's ``config`` and ``weights/latest`` queryables), ``loop()`` (its work until stopped),
``on_command`` (Control messages addressed to it: ``stop`` for all), ``heartbeat_fields`` (its Heartbeat), a
Prometheus server when ``--metrics-port`` is given, and ``close()``. :func:`service_main` is the whole ``__main__``
of a service: the shared flags (:class:`ServiceOptions` + the service's own options dataclass + the bus flags),
logging, signals, session, run, one ``error:`` line for a user mistake."""

from __future__ import annotations

import abc
import argparse
import logging
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar

from . import options as optmod
from .bus import keys, wire
from .bus.channels import RunBus
from .errors import UserError
from .ratelimit import RateLimitedLog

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


class Inbox:
    """The newest few payloads a bus callback stashed (weights: decoded later, between chunks / evaluations).
    More than one, so a garbage message arriving after a valid one cannot knock the valid one out."""

    def __init__(self, size: int = 4) -> None:
        self._items: deque[tuple[bytes, float]] = deque(maxlen=size)
        self._lock = threading.Lock()

    def put(self, payload: bytes, arrived: float | None = None) -> None:
        with self._lock:
            self._items.append((payload, time.time() if arrived is None else arrived))

    def put_if_empty(self, payload: bytes, arrived: float = 0.0) -> None:
        """A queried payload: only when nothing newer came in by broadcast meanwhile."""
        with self._lock:
            if not self._items:
                self._items.append((payload, arrived))

    def take(self) -> list[tuple[bytes, float]]:
        """Everything stashed, newest first (and the inbox emptied)."""
        with self._lock:
            items, self._items = list(self._items), deque(maxlen=self._items.maxlen)
        return items[::-1]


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


@dataclass(kw_only=True)
class ServiceOptions:
    """The flags every service takes (its own options dataclass adds the rest; the bus flags come from
    ``bus/session.py:add_bus_args``)."""

    data_root: Path
    """the SoundSpaces tree (the learner's dataset, on this machine; saavn data make --preset tiny)."""
    run_id: str = "default"
    """the run to join (bus key prefix saavn/<run_id>/; default $SAAVN_RUN_ID or 'default')."""
    id: str = ""
    """this instance's id (default <role>-<random>); chunks and heartbeats carry it."""
    metrics_port: int | None = None
    """Prometheus port (default: no metrics server; 0 = any free port)."""
    metrics_addr: str = "127.0.0.1"
    """address the metrics server binds (loopback unless told otherwise; 0.0.0.0 to be scraped by another host)."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N or auto (CUDA when present)."""
    threads: int = 1
    """torch CPU threads."""
    log_level: str = "INFO"
    _ranges: ClassVar[dict[str, tuple]] = {"metrics_port": (0, 65535), "threads": (1, 256)}

    def check(self) -> None:
        """User mistakes the flags alone do not catch (one line each)."""
        check_data_root(self.data_root)
        keys.check_id(self.run_id, "--run-id")
        if self.id:
            keys.check_id(self.id, "--id")


class Service(abc.ABC):
    """The shape of every service; subclasses set ROLE and implement ``loop`` (and ``setup`` when they wait)."""

    ROLE: ClassVar[str]
    FIXED_ID: ClassVar[str | None] = None
    """the id of a role with one instance per run (default: <role>-<random>)."""

    def __init__(self, bus: RunBus, opts: ServiceOptions, stop: threading.Event, metrics_cls: type) -> None:
        self.bus, self.opts, self.stop = bus, opts, stop
        self.id = opts.id or self.FIXED_ID or instance_id(self.ROLE)
        self.status = "starting"
        self.metrics = metrics_cls(bus.run_id, self.id)  # a telemetry.py ServiceMetrics subclass
        self.port = self.metrics.serve(opts.metrics_port, opts.metrics_addr) if opts.metrics_port is not None else 0
        self.heart: Heartbeater | None = None
        self.warn = RateLimitedLog(log)

    # --- what a service overrides ---------------------------------------------------------------------------------
    def heartbeat_fields(self) -> dict[str, Any]:
        """The keyword fields of this instance's ``wire.Heartbeat`` (status, policy_version, steps, counters ...)."""
        return {"status": self.status}

    def on_command(self, ctl: wire.Control) -> None:
        """A Control addressed to this instance (its id, its role or all)."""
        if ctl.command == "stop":
            log.info("%s %s: stop requested over the bus", self.ROLE, self.id)
            self.stop.set()

    def setup(self) -> bool:
        """Start-up (e.g. wait for the run's configuration and weights): False when stopped while waiting."""
        return True

    @abc.abstractmethod
    def loop(self) -> int:
        """The service's work until stopped (or done) → exit code."""

    # --- the skeleton ------------------------------------------------------------------------------------------------
    def start(self, heartbeat_s: float = 1.0) -> None:
        """Heartbeats and Control start flowing (before setup, so a waiting instance is visible)."""
        if self.heart is None:
            self.heart = Heartbeater(self.bus, self.ROLE, self.id, self.heartbeat_fields, heartbeat_s, self.port)
            self.bus.subscribe_control(self._on_control)
            self.bus.declare_alive(self.ROLE, self.id)  # membership: withdrawn by zenoh when this session ends

    def run(self) -> int:
        self.start()
        if not self.setup():
            return 0
        return self.loop()

    def decode(self, payload: bytes, cls: type, kind: str, **kw: Any) -> Any:
        """A message of this run, or None: a refusal is counted (``saavn_messages_rejected_total``) and logged at
        most once a minute per kind and reason, so a flood of garbage neither fills the log nor slows us down."""
        try:
            return wire.decode(payload, cls, run_id=self.bus.run_id, **kw)
        except wire.WireError as exc:
            self.metrics.messages_rejected.labels(kind=kind, reason=exc.reason).inc()
            self.warn.warning(f"{kind}/{exc.reason}", "%s message refused: %s", kind, exc)
            return None

    def _on_control(self, _key: str, payload: bytes) -> None:
        ctl = self.decode(payload, wire.Control, "control")
        if ctl is not None and ctl.addressed_to(self.ROLE, self.id):
            self.on_command(ctl)

    def adopt_heartbeat(self, cfg: Any) -> None:
        """Beat at the run's ``dist.heartbeat_s`` from now on (its one owner: the served run config; until it
        arrives, the default of ``start``)."""
        if self.heart is not None:
            self.heart.period = cfg.dist.heartbeat_s

    def close(self) -> None:
        self.status = "stopping"
        if self.heart is not None:
            self.heart.beat()  # the last one says 'stopping'
            self.heart.close()
        self.metrics.close()


def service_parser(options_cls: type, *, prog: str, doc: str, role: str) -> argparse.ArgumentParser:
    """The flags of a service: the bus's (with its certificate role) and its options dataclass's."""
    from .bus.session import add_bus_args

    p = argparse.ArgumentParser(prog=prog, description=doc.strip().splitlines()[0])
    add_bus_args(p, role=role)
    optmod.add_options(p.add_argument_group(f"{role} options"), options_cls)
    p.set_defaults(run_id=os.environ.get("SAAVN_RUN_ID", "default"))
    return p


def service_main(options_cls: type, make: Callable[[RunBus, Any, threading.Event], Service], argv: list[str] | None,
                 *, prog: str, doc: str, role: str) -> int:
    """The ``__main__`` of a service: parse, log, open the bus, build, run, close; a user mistake is one line."""
    from .bus.session import bus_config_from_args, close_session, open_session

    args = service_parser(options_cls, prog=prog, doc=doc, role=role).parse_args(argv)
    setup_logging(args.log_level)
    stop = stop_on_signals()

    def body() -> int:
        import torch

        opts = optmod.from_args(options_cls, args)
        opts.check()
        torch.set_num_threads(opts.threads)
        session = open_session(bus_config_from_args(args))
        bus = RunBus(session, opts.run_id)
        code = 1
        try:
            svc = make(bus, opts, stop)
            try:
                code = svc.run()
                return code
            finally:
                svc.close()
        finally:
            if not close_session(session, bus):
                logging.shutdown()
                os._exit(code)  # a wedged zenoh teardown must not keep a finished service alive

    return exit_on_user_error(body)
