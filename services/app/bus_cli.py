"""CLI sub-commands of the distribution layer: ``saavn router``, ``saavn certs`` and ``saavn episodes render``."""

from __future__ import annotations

import argparse
from pathlib import Path


def _router(args: argparse.Namespace) -> int:
    from saavn_common.bus.router import run
    return run(args)


def _certs(args: argparse.Namespace) -> int:
    from saavn_common.bus.certs import ROLES, make_certs
    hosts = [h for item in args.hosts or [] for h in item.split(",") if h.strip()]
    out = make_certs(Path(args.out).resolve(), hosts=hosts, days=args.days, overwrite=args.force)
    print(f"{out}: ca.crt and {', '.join(ROLES)} (.crt, .key mode 0600); the CA key is not kept")
    print(f"use: --certs {out} (or SAAVN_CERTS={out}) on the router and every service")
    return 0


def _render(args: argparse.Namespace) -> int:
    from services.app.episode_maps import render_run
    paths = render_run(args.run_dir, args.out, limit=args.limit, env=args.env, episode_id=args.episode)
    for p in paths:
        print(p)
    print(f"{len(paths)} trajectory map(s) written")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from saavn_common.bus.router import add_args
    p = subparsers.add_parser("router", help="run the zenoh router of a run (listens on tcp/0.0.0.0:7447)",
                              description="A zenoh session in router mode; services connect with "
                                          "--connect tcp/HOST:7447. Multicast scouting is off unless --multicast.")
    add_args(p)
    p.set_defaults(func=_router)

    c = subparsers.add_parser("certs", help="make a throwaway CA and one certificate per bus role (mutual TLS)",
                              description="Writes ca.crt and <role>.crt/<role>.key for router, learner, sim_worker, "
                                          "evaluator and operator into --out (keys mode 0600). The router, every "
                                          "service and the operator take it with --certs DIR (or SAAVN_CERTS); "
                                          "remote worker machines need only ca.crt, sim_worker.crt, sim_worker.key.")
    c.add_argument("--out", required=True, help="directory to write (created, mode 0700)")
    c.add_argument("--hosts", action="append", default=None, metavar="HOST[,HOST...]",
                   help="extra names or addresses of the router that clients dial (always: localhost, router, "
                        "127.0.0.1, ::1); repeatable")
    c.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    c.add_argument("--force", action="store_true", help="replace an existing set in --out")
    c.set_defaults(func=_certs)

    ep = subparsers.add_parser("episodes", help="recorded episodes of a run")
    sub = ep.add_subparsers(dest="episodes_command", metavar="ACTION")
    sub.required = True
    r = sub.add_parser("render", help="draw top-down trajectory maps (agent, attacker, goal) as PNG")
    r.add_argument("run_dir", help="run directory (searched recursively for .mcap recordings) or one .mcap file")
    r.add_argument("--out", default=None, help="output directory (default RUN_DIR/renders)")
    r.add_argument("--limit", type=int, default=20, help="render at most this many episodes (default 20)")
    r.add_argument("--env", default=None, help="only episodes of this environment (clean, P_random, train, ...)")
    r.add_argument("--episode", default=None, help="only the episode with this id")
    r.set_defaults(func=_render)
