"""Zenoh session helpers: endpoints from the command line -> zenoh.Config -> session.

Every service is a *client* of one router (``--connect tcp/HOST:7447``); the router *listens*
(``--listen tcp/0.0.0.0:7447``). Multicast scouting is off by default so two runs on one LAN never find each
other by accident; ``--multicast`` turns it back on for ad-hoc peer discovery.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import socket
from dataclasses import dataclass, field
from typing import Literal, Sequence

import zenoh

from ..errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
DEFAULT_CONNECT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_LISTEN = f"tcp/0.0.0.0:{DEFAULT_PORT}"
Mode = Literal["client", "peer", "router"]

# protocol/address[:port][#config]; zenoh accepts more protocols, these are the ones we document and test.
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9a-fA-F:.]+\]|[^/\s:#]+)(:\d{1,5})?(#\S*)?")


def check_endpoint(endpoint: str) -> str:
    m = _ENDPOINT.fullmatch(endpoint.strip())
    if m is None:
        raise ConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/HOST:PORT (e.g. {DEFAULT_CONNECT})")
    proto, _host, port, _ = m.groups()
    if proto != "unixsock-stream":
        if port is None:
            raise ConfigError(f"zenoh endpoint {endpoint!r} needs a port (e.g. tcp/HOST:{DEFAULT_PORT})")
        if not 0 <= int(port[1:]) <= 65535:
            raise ConfigError(f"zenoh endpoint {endpoint!r}: port out of range")
    return endpoint.strip()


@dataclass
class BusConfig:
    mode: Mode = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    multicast: bool = False
    connect_timeout_s: float = 10.0
    shared_memory: bool = True
    """zenoh's shared-memory transport: large payloads between processes of one host (or of network namespaces
    sharing /dev/shm) skip the socket. Off forces every byte over the link (namespace tests, link benchmarks)."""

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"zenoh mode {self.mode!r} must be client, peer or router")
        self.connect = [check_endpoint(e) for e in self.connect]
        self.listen = [check_endpoint(e) for e in self.listen]
        if self.mode == "client" and not self.connect and not self.multicast:
            self.connect = [DEFAULT_CONNECT]

    def to_zenoh(self) -> zenoh.Config:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.mode == "client":
            # Fail the open with a clear error instead of retrying forever when no router answers.
            cfg.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout_s * 1000)))
            cfg.insert_json5("connect/exit_on_failure", "true")
        return cfg


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session; a client that reaches no router raises ConfigError naming the endpoints."""
    try:
        session = zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        where = ", ".join(cfg.connect or cfg.listen) or "multicast scouting"
        raise ConfigError(f"cannot open zenoh {cfg.mode} session ({where}): {str(exc).split(' at ')[0]}") from None
    log.info("zenoh %s session %s (connect=%s listen=%s)", cfg.mode, session.zid(), cfg.connect, cfg.listen)
    return session


def add_bus_args(parser: argparse.ArgumentParser, *, listen_default: Sequence[str] = ()) -> None:
    g = parser.add_argument_group("bus (zenoh)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"router endpoint to connect to, repeatable (default {DEFAULT_CONNECT} for clients)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable" + (f" (default {listen_default[0]})" if listen_default else ""))
    g.add_argument("--multicast", action="store_true", help="enable zenoh multicast scouting (off by default)")
    g.add_argument("--no-shm", dest="shared_memory", action="store_false",
                   help="disable zenoh's shared-memory transport between processes of one host")
    parser.set_defaults(_listen_default=list(listen_default))


def bus_config_from_args(args: argparse.Namespace, mode: Mode = "client") -> BusConfig:
    listen = args.listen if args.listen else list(getattr(args, "_listen_default", []))
    return BusConfig(mode=mode, connect=list(args.connect or []), listen=list(listen), multicast=args.multicast,
                     shared_memory=args.shared_memory)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (for tests and the embedded cluster)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
