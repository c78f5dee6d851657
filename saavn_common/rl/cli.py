"""`saavn train-gym` (PPO core on a gymnasium benchmark) and `saavn train --local` (single-process SAAVN)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..errors import UserError

log = logging.getLogger(__name__)


def _train_gym(args: argparse.Namespace) -> int:
    from .train_gym import cli_config, train_gym

    if args.steps < 1:
        raise UserError("--steps must be >= 1")
    res = train_gym(args.env, seed=args.seed, steps=args.steps, num_envs=args.num_envs,
                    cfg=cli_config(args.lr, args.threads), target=args.target, window=args.window,
                    out=Path(args.out) if args.out else None, stop_at_target=args.stop_at_target)
    hit = "never" if res.steps_to_target is None else str(res.steps_to_target)
    print(f"{args.env} seed {args.seed}: steps to mean return >= {args.target:g} over the last {args.window} "
          f"episodes: {hit}; final mean {res.final_mean_return:.1f} after {res.steps} steps "
          f"({res.episodes} episodes, {res.wall_s:.0f} s)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-gym", help="train the PPO core on a gymnasium env (CartPole-v1 proof)")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=500_000)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1)")
    p.add_argument("--target", type=float, default=475.0)
    p.add_argument("--window", type=int, default=20, help="episodes in the running mean")
    p.add_argument("--out", default=None, help="directory for a JSON result with the learning curve")
    p.add_argument("--stop-at-target", action="store_true")
    p.set_defaults(func=_train_gym)
