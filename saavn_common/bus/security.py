"""What a launcher (``saavn up``, a test harness) calls to run a whole cluster over mutual TLS + access control.

    certs = prepare_run_certs(run_dir)               # RUN_DIR/certs, made once, reused on --resume
    cmd += child_bus_args(certs)                     # every child: router, learner, workers, evaluator
    session = open_session(operator_bus_config(endpoint, certs))   # the launcher's own monitoring session

``--insecure`` runs: ``child_bus_args(None, insecure=True)`` and ``operator_bus_config(endpoint, None,
insecure=True)``; the router and every service then log the one warning line themselves.
"""

from __future__ import annotations

import os
from pathlib import Path

from .certs import CA_FILE, ROLES, make_certs
from .session import BusConfig

RUN_CERTS_DIR = "certs"


def prepare_run_certs(run_dir: str | os.PathLike, hosts: tuple[str, ...] = ()) -> Path:
    """``RUN_DIR/certs`` holding a complete ``saavn certs`` set: reused when one is there (a resumed run keeps
    its CA), else made (a fresh throwaway CA). ``hosts``: extra names the router certificate carries."""
    d = Path(run_dir) / RUN_CERTS_DIR
    if (d / CA_FILE).is_file() and all((d / f"{r}.{x}").is_file() for r in ROLES for x in ("crt", "key")):
        return d
    return make_certs(d, hosts=hosts, overwrite=True)


def child_bus_args(certs: str | os.PathLike | None, insecure: bool = False) -> list[str]:
    """Bus flags to append to a child's command line (each child picks its own role's files from the
    directory)."""
    if insecure:
        return ["--insecure"]
    if certs is None:
        raise ValueError("child_bus_args needs a certificates directory unless insecure")
    return ["--certs", str(certs)]


def operator_bus_config(endpoint: str, certs: str | os.PathLike | None, insecure: bool = False) -> BusConfig:
    """The launcher's own session: the operator identity (reads heartbeats and eval results, sends Control)."""
    return BusConfig(mode="client", connect=[endpoint], shared_memory=False, role="operator",
                     certs=None if insecure else certs, insecure=insecure)
