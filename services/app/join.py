"""Workers on other machines, in two commands: ``saavn up --listen HOST:PORT`` exposes the run's router there and
writes ``RUN_DIR/join.json``; ``saavn join join.json --data-root DIR`` on another machine starts sim workers that
train with the run.

The bundle (``join_bundle.py``) is a secret: it holds the run's worker key.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from saavn_common.bus.keys import check_id
from saavn_common.errors import UserError
from services.app.join_bundle import install_certs, read_bundle


def _join(args: argparse.Namespace) -> int:
    from services.app.cluster import ensure_data, port_picker
    from services.app.supervisor import Child, ClusterError, Supervisor
    from services.sim_worker.options import WorkerOptions

    if args.workers < 1:
        raise UserError("--workers must be >= 1")
    bundle = read_bundle(Path(args.bundle))
    state = Path(args.state_dir or Path(args.data_root).resolve().parent / f"saavn-join-{bundle['run_id']}")
    data_root = ensure_data(Path(args.data_root), bundle["data_preset"], allow_make=args.make_data)
    bus = ["--connect", bundle["endpoint"]]
    bus += ["--certs", str(install_certs(bundle, state / "certs"))] if bundle["secure"] else ["--insecure"]
    sup = Supervisor(args.restart_budget)
    ports = port_picker()
    prefix = args.id_prefix or f"{os.uname().nodename.split('.')[0]}-{os.getpid()}"
    names = []
    for i in range(args.workers):
        wid = check_id(f"{prefix}-{i + 1}"[:64], "worker id")
        port = ports() if args.metrics else None
        opts = WorkerOptions(run_id=bundle["run_id"], data_root=data_root, id=wid, num_envs=args.num_envs,
                             seed=args.seed * 1000 + i + 1 if args.seed is not None else None,
                             metrics_port=port, metrics_addr=args.metrics_addr, exit_when_done=True,
                             wait_timeout=args.wait_timeout)
        sup.add(Child(wid, opts.command(*bus), state / "logs" / f"{wid}.log", metrics_port=port or 0))
        names.append(wid)
    print(f"saavn join: run {bundle['run_id']} at {bundle['endpoint']}: {args.workers} worker(s) "
          f"({', '.join(names)}), logs in {state / 'logs'}", file=sys.stderr, flush=True)
    try:
        for c in sup.children.values():
            sup.spawn(c)
        while not all(c.done for c in sup.children.values()):
            time.sleep(0.5)
            sup.poll(finished_ok=tuple(names))
    except ClusterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("saavn join: stopping the workers", file=sys.stderr)
        return 130
    finally:
        sup.stop(timeout_s=30.0, last=())
    print("saavn join: the run reached its steps; workers exited", file=sys.stderr)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("join", help="start sim workers on this machine for a run elsewhere (its join bundle)",
                              description="Reads RUN_DIR/join.json of `saavn up --listen HOST:PORT` (copied to "
                                          "this machine), installs the worker certificate owner-only, and runs "
                                          "--workers sim workers against the run's router until the run reaches "
                                          "its steps (crashed workers are restarted).")
    p.add_argument("bundle", help="the run's join.json")
    p.add_argument("--data-root", required=True, help="this machine's copy of the run's data (same preset)")
    p.add_argument("--make-data", action="store_true", help="generate the bundle's data preset at --data-root "
                   "when it is missing or incomplete (deterministic: the same tree as the run's)")
    p.add_argument("--workers", type=int, default=1, help="sim worker processes on this machine (default 1)")
    p.add_argument("--num-envs", type=int, default=None, help="environments per worker (default: the run's)")
    p.add_argument("--id-prefix", default=None, help="worker ids PREFIX-1, PREFIX-2 ... (default HOSTNAME-PID)")
    p.add_argument("--seed", type=int, default=None, help="seed the workers' environments (default: from ids)")
    p.add_argument("--metrics", action="store_true", help="a Prometheus endpoint per worker (ports printed in logs)")
    p.add_argument("--metrics-addr", default="127.0.0.1", help="address the metrics endpoints bind (0.0.0.0: "
                   "reachable from the Prometheus host)")
    p.add_argument("--wait-timeout", type=float, default=None, help="seconds a worker waits for the learner")
    p.add_argument("--restart-budget", type=int, default=5, help="restarts per worker after crashes")
    p.add_argument("--state-dir", default=None, help="where the certificates and logs go (default: beside "
                   "--data-root, saavn-join-RUN_ID)")
    p.set_defaults(func=_join)
