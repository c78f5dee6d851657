"""Zenoh session helpers: endpoints and certificates from the command line -> zenoh.Config -> session.

Every service is a *client* of one router (``--connect tcp/HOST:7447``); the router *listens*
(``--listen tcp/0.0.0.0:7447``). Multicast scouting is off by default so two runs on one LAN never find each
other by accident; ``--multicast`` turns it back on for ad-hoc peer discovery.

Secure by default (docs/security.md): with a certificates directory (``--certs DIR`` or ``$SAAVN_CERTS``, made by
``saavn certs --out DIR``) every link is mutual TLS -- a ``tcp/`` endpoint is carried as ``tls/`` on the same
port -- each party presents its role's certificate, and a router enforces the access-control list of
``acl.py`` on the certificates' common names. Without certificates a session refuses to open unless
``--insecure`` (or ``SAAVN_INSECURE=1``) says plain TCP on purpose, which logs one warning line.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import os
import re
import socket
import threading
from dataclasses import dataclass, field
from typing import Literal, Sequence

import zenoh

from ..errors import ConfigError
from .certs import ROLES

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
DEFAULT_CONNECT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_LISTEN = f"tcp/0.0.0.0:{DEFAULT_PORT}"
Mode = Literal["client", "peer", "router"]
CERTS_ENV = "SAAVN_CERTS"
INSECURE_ENV = "SAAVN_INSECURE"
ACL_ENV = "SAAVN_BUS_ACL"
# True would let a process with neither certificates nor --insecure, whose endpoints are all loopback, run plain TCP
# with a warning (the transition before saavn up provisioned certificates); off: secure by default everywhere.
LOOPBACK_FALLBACK = False
_HOW_CERTS = f"make certificates with `saavn certs --out DIR` and pass --certs DIR (or set {CERTS_ENV}=DIR)"
_HOW = f"{_HOW_CERTS}, or pass --insecure (or {INSECURE_ENV}=1) for plain TCP without access control"

# protocol/address[:port][#config]; zenoh accepts more protocols, these are the ones we document and test.
_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9a-fA-F:.]+\]|[^/\s:#]+)(:\d{1,5})?(#\S*)?")
_warned_insecure = False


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


def _is_loopback(endpoint: str) -> bool:
    m = _ENDPOINT.fullmatch(endpoint)
    host = m.group(2).strip("[]") if m else ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _env_flag(name: str) -> bool | None:
    v = os.environ.get(name, "").strip().lower()
    if not v:
        return None
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"{name}={os.environ[name]!r} must be 1 or 0")


@dataclass
class BusConfig:
    mode: Mode = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    multicast: bool = False
    connect_timeout_s: float = 10.0
    chunk_rate_hz: float = 200.0
    """router: most trajectory-chunk messages per second one session may put (a worker sends a few per second);
    0 = unlimited."""
    shared_memory: bool = True
    """zenoh's shared-memory transport: large payloads between processes of one host (or of network namespaces
    sharing /dev/shm) skip the socket. Off forces every byte over the link (namespace tests, link benchmarks)."""
    role: str | None = None
    """whose certificate this session presents (router, learner, sim_worker, evaluator, operator); None: router
    for a router-mode session, else operator."""
    certs: str | os.PathLike | None = None
    """``saavn certs`` directory (ca.crt, <role>.crt, <role>.key); None: $SAAVN_CERTS unless insecure."""
    insecure: bool | None = None
    """plain TCP, no certificates, no access control (one warning line); None: $SAAVN_INSECURE (default off)."""
    acl: bool | None = None
    """a secure router enforces the access-control list (acl.py); None: on unless $SAAVN_BUS_ACL=0 (off leaves
    mTLS on and lets every authenticated role do everything: for tests that play several roles in one session)."""

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"zenoh mode {self.mode!r} must be client, peer or router")
        self.connect = [check_endpoint(e) for e in self.connect]
        self.listen = [check_endpoint(e) for e in self.listen]
        if self.mode == "client" and not self.connect and not self.multicast:
            self.connect = [DEFAULT_CONNECT]
        if self.role is None:
            self.role = "router" if self.mode == "router" else "operator"
        if self.role not in ROLES:
            raise ConfigError(f"bus role {self.role!r} must be one of {', '.join(ROLES)}")
        if self.insecure and self.certs is not None:
            raise ConfigError("--certs and --insecure exclude each other; give one")
        env_certs = os.environ.get(CERTS_ENV, "").strip() or None
        if self.insecure is None:
            env_insecure = bool(_env_flag(INSECURE_ENV))
            if self.certs is None and env_insecure and env_certs:
                raise ConfigError(f"both {CERTS_ENV} and {INSECURE_ENV} are set; unset one")
            self.insecure = env_insecure and self.certs is None
        if not self.insecure and self.certs is None:
            self.certs = env_certs
        if self.acl is None:
            self.acl = _env_flag(ACL_ENV) is not False

    @property
    def secure(self) -> bool:
        """mTLS on every link (certificates given); False: plain TCP (insecure, or the loopback fallback)."""
        return not self.insecure and self.certs is not None

    def _check_security(self) -> None:
        if self.secure:
            return
        eps = self.connect + self.listen
        if any(e.startswith(("tls/", "quic/")) for e in eps):
            raise ConfigError(f"a tls/ endpoint needs certificates: {_HOW_CERTS}")
        if self.insecure:
            _warn_once("bus: --insecure: plain TCP without certificates or access control; anyone who reaches "
                       "the router can read and forge this run's traffic")
            return
        if LOOPBACK_FALLBACK and eps and not self.multicast and all(_is_loopback(e) for e in eps):
            _warn_once("bus: no certificates: plain TCP on loopback without access control (transitional: saavn "
                       "up does not provision certificates yet); pass --certs DIR or --insecure")
            return
        raise ConfigError(f"the bus is secure by default and no certificates were given: {_HOW}")

    def endpoints(self, which: Literal["connect", "listen"]) -> list[str]:
        """The endpoints zenoh gets: under mTLS ``tcp/`` becomes ``tls/`` (same host and port)."""
        eps = self.connect if which == "connect" else self.listen
        if not self.secure:
            return list(eps)
        out = []
        for e in eps:
            proto = e.split("/", 1)[0]
            if proto == "tcp":
                e = "tls/" + e[4:]
            elif proto != "tls":
                raise ConfigError(f"zenoh endpoint {e!r} cannot carry mutual TLS; use tcp/HOST:PORT or "
                                  f"tls/HOST:PORT (or --insecure)")
            out.append(e)
        return out

    def to_zenoh(self) -> zenoh.Config:
        self._check_security()
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(self.endpoints("connect")))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(self.endpoints("listen")))
        if self.mode == "client":
            # Fail the open with a clear error instead of retrying forever when no router answers.
            cfg.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout_s * 1000)))
            cfg.insert_json5("connect/exit_on_failure", "true")
        if self.secure:
            from .certs import role_files
            f = role_files(self.certs, self.role)
            # the same certificate for both directions: a router listens with it, a client presents it
            cfg.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": str(f.ca), "enable_mtls": True,
                "listen_certificate": str(f.cert), "listen_private_key": str(f.key),
                "connect_certificate": str(f.cert), "connect_private_key": str(f.key),
                "verify_name_on_connect": True}))
            if self.mode == "router" and self.acl:
                from .acl import access_control
                cfg.insert_json5("access_control", json.dumps(access_control()))
        if self.mode == "router" and self.chunk_rate_hz > 0:
            # Per session (zenoh builds one interceptor per transport): a peer that floods the chunk keys is cut
            # to this rate in the router, in Rust, before any Python callback of the learner sees the messages.
            cfg.insert_json5("downsampling", json.dumps([{
                "flows": ["ingress"], "messages": ["put"],
                "rules": [{"key_expr": "saavn/*/chunks/*", "freq": float(self.chunk_rate_hz)}]}]))
        return cfg


def _warn_once(line: str) -> None:
    global _warned_insecure
    if not _warned_insecure:
        _warned_insecure = True
        log.warning(line)


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session; a client that reaches no router raises ConfigError naming the endpoints."""
    zcfg = cfg.to_zenoh()
    try:
        session = zenoh.open(zcfg)
    except zenoh.ZError as exc:
        eps = cfg.endpoints("connect") or cfg.endpoints("listen")
        where = ", ".join(eps) or "multicast scouting"
        hint = ""
        if cfg.mode == "client":
            hint = (" (mutual TLS as " + cfg.role + ": the router must hold a certificate of the same CA naming "
                    "this host, `saavn certs --hosts`)" if cfg.secure else
                    " (plain TCP: a router with certificates refuses it, pass --certs DIR)")
        raise ConfigError(f"cannot open zenoh {cfg.mode} session ({where}): "
                          f"{str(exc).split(' at ')[0]}{hint}") from None
    log.info("zenoh %s session %s (connect=%s listen=%s, %s)", cfg.mode, session.zid(), cfg.endpoints("connect"),
             cfg.endpoints("listen"), f"mTLS as {cfg.role}" if cfg.secure else "plain TCP")
    return session


def close_session(session: zenoh.Session, *entities: object, timeout_s: float = 10.0) -> bool:
    """Undeclare ``entities`` (anything with ``close()``, e.g. a RunBus) and close ``session``, bounded in time.

    Zenoh's teardown can wedge while its runtime is busy with a peer (seen once in CI on a loaded machine: a
    process that had done its work never exited). A service that has finished must still exit, so the close
    runs on a daemon thread; if it has not returned after ``timeout_s`` we log it and go on. Returns whether
    the close finished."""

    def teardown() -> None:
        for entity in entities:
            try:
                entity.close()  # type: ignore[attr-defined]
            except Exception as exc:  # a half-closed session: closing the session below still matters
                log.debug("close %s: %s", type(entity).__name__, exc)
        session.close()

    thread = threading.Thread(target=teardown, name="zenoh-close", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        log.warning("zenoh session close did not return within %.0f s; exiting without it", timeout_s)
        return False
    return True


_PROG_ROLES = {"services.learner": "learner", "services.sim_worker": "sim_worker",
               "services.evaluator": "evaluator", "router": "router"}


def _role_of(parser: argparse.ArgumentParser) -> str:
    """TRANSITIONAL: the role of a call site that does not pass ``role=`` yet, from its program name."""
    for name, role in _PROG_ROLES.items():
        if parser.prog.endswith(name):
            return role
    return "operator"


def add_bus_args(parser: argparse.ArgumentParser, *, listen_default: Sequence[str] = (),
                 role: str | None = None) -> None:
    """The bus flags of a service. ``role`` names the certificate it presents (router, learner, sim_worker,
    evaluator, operator); None (call sites not updated yet) guesses it from ``parser.prog``."""
    role = role or _role_of(parser)
    if role not in ROLES:
        raise ValueError(f"bus role {role!r} must be one of {ROLES}")
    g = parser.add_argument_group("bus (zenoh)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"router endpoint to connect to, repeatable (default {DEFAULT_CONNECT} for clients)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable" + (f" (default {listen_default[0]})" if listen_default else ""))
    g.add_argument("--multicast", action="store_true", help="enable zenoh multicast scouting (off by default)")
    g.add_argument("--no-shm", dest="shared_memory", action="store_false",
                   help="disable zenoh's shared-memory transport between processes of one host")
    g.add_argument("--certs", default=None, metavar="DIR",
                   help=f"certificates directory from `saavn certs` (default ${CERTS_ENV}): mutual TLS, this "
                        f"process presents {role}.crt")
    g.add_argument("--insecure", action="store_true", default=None,
                   help=f"plain TCP without certificates or access control (or {INSECURE_ENV}=1)")
    parser.set_defaults(_listen_default=list(listen_default), _bus_role=role)


def bus_config_from_args(args: argparse.Namespace, mode: Mode = "client") -> BusConfig:
    listen = args.listen if args.listen else list(getattr(args, "_listen_default", []))
    role = "router" if mode == "router" else getattr(args, "_bus_role", None)
    return BusConfig(mode=mode, connect=list(args.connect or []), listen=list(listen), multicast=args.multicast,
                     shared_memory=args.shared_memory, role=role, certs=getattr(args, "certs", None),
                     insecure=getattr(args, "insecure", None))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (for tests and the embedded cluster)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
