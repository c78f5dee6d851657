"""The zenoh router of a run: ``python -m saavn_common.bus.router --listen tcp/0.0.0.0:7447`` (or ``saavn router``).

A plain zenoh session in router mode (no zenohd binary needed). It forwards all ``saavn/**`` traffic between its
clients; it holds no state of its own, so restarting it only costs the clients a reconnect. ``--metrics-port``
exposes how many sessions are attached (``saavn_router_transports``).

With certificates (``--certs DIR`` / ``$SAAVN_CERTS``) it accepts only mutual-TLS links from holders of a
certificate of the same CA and enforces the access-control list of ``acl.py`` on them (docs/security.md).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import dataclasses
import threading

import zenoh

from .session import DEFAULT_LISTEN, BusConfig, add_bus_args, bus_config_from_args, close_session, open_session

log = logging.getLogger("saavn.router")


class Router:
    """A router-mode session; ``close()`` (or the context manager) ends it."""

    def __init__(self, cfg: BusConfig, metrics_port: int | None = None, metrics_addr: str = "127.0.0.1") -> None:
        if cfg.mode != "router":
            cfg = dataclasses.replace(cfg, mode="router", role="router")
        if not cfg.listen:
            cfg.listen = [DEFAULT_LISTEN]
        self.cfg = cfg
        self.session = open_session(cfg)
        self.telemetry = None
        self._listener = None
        if metrics_port is not None:
            from ..telemetry import RouterMetrics
            self.telemetry = RouterMetrics(run_id="", instance_id="router")
            self.telemetry.serve(metrics_port, metrics_addr)
        try:
            self._listener = self.session.info.declare_transport_events_listener(self._on_transport, history=True)
        except Exception as exc:  # older zenoh builds: transport counting is a nicety, routing still works
            log.debug("transport events unavailable: %s", exc)

    def _on_transport(self, event: "zenoh.TransportEvent") -> None:
        n = len(list(self.session.info.transports()))
        log.info("transport %s: %s %s (now %d)", event.kind, event.transport.whatami, event.transport.zid, n)
        if self.telemetry is not None:
            self.telemetry.transports.set(n)

    def close(self) -> None:
        if self.telemetry is not None:
            self.telemetry.close()
        close_session(self.session)

    def __enter__(self) -> "Router":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_args(p: argparse.ArgumentParser) -> None:
    add_bus_args(p, listen_default=[DEFAULT_LISTEN], role="router")
    p.add_argument("--metrics-port", type=int, default=None,
                   help="Prometheus port (default: no metrics server; 0 = any free port)")
    p.add_argument("--metrics-addr", default="127.0.0.1",
                   help="address the metrics server binds (loopback unless told otherwise; 0.0.0.0 to be scraped "
                        "by another host)")


def run(args: argparse.Namespace) -> int:
    router = Router(bus_config_from_args(args, mode="router"), metrics_port=args.metrics_port,
                    metrics_addr=args.metrics_addr)
    cfg = router.cfg
    log.info("router %s listening on %s (multicast scouting %s; %s)", router.session.zid(),
             ", ".join(cfg.endpoints("listen")), "on" if cfg.multicast else "off",
             ("mutual TLS, access control " + ("on" if cfg.acl else "OFF")) if cfg.secure else "plain TCP")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    finally:
        router.close()
        log.info("router stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    from ..errors import UserError
    p = argparse.ArgumentParser(prog="python -m saavn_common.bus.router", description=__doc__.splitlines()[0])
    add_args(p)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
