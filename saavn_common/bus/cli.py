"""CLI sub-commands of the distribution layer: ``saavn router`` and ``saavn episodes render``."""

from __future__ import annotations

import argparse


def _router(args: argparse.Namespace) -> int:
    from .router import run
    return run(args)


def _render(args: argparse.Namespace) -> int:
    from .recording import render_run
    paths = render_run(args.run_dir, args.out, limit=args.limit, env=args.env, episode_id=args.episode)
    for p in paths:
        print(p)
    print(f"{len(paths)} trajectory map(s) written")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from .router import add_args
    p = subparsers.add_parser("router", help="run the zenoh router of a run (listens on tcp/0.0.0.0:7447)",
                              description="A zenoh session in router mode; services connect with "
                                          "--connect tcp/HOST:7447. Multicast scouting is off unless --multicast.")
    add_args(p)
    p.set_defaults(func=_router)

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
