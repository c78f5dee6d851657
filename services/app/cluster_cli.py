"""``saavn up``: the whole distributed run (router, learner, workers, evaluator) as local processes."""

from __future__ import annotations

import argparse
from pathlib import Path


def _up(args: argparse.Namespace) -> int:
    from services.app.cluster import Cluster, UpOptions

    opts = UpOptions(out=Path(args.out), preset=args.preset, variant=args.variant, workers=args.workers, remote_workers=args.remote_workers,
                     steps=args.steps, data_root=Path(args.data_root) if args.data_root else None,
                     config_file=args.config, overrides=list(args.set), num_envs=args.num_envs,
                     eval_every=args.eval_every, eval_episodes=args.eval_episodes, eval_envs=args.eval_envs, final_eval=not args.no_final_eval,
                     device=args.device, seed=args.seed, run_id=args.run_id, resume=args.resume,
                     actor_nice=args.actor_nice, pin_cpus=args.pin_cpus, restart_budget=args.restart_budget, make_data=args.make_data,
                     insecure=args.insecure, listen=args.listen)
    return Cluster(opts).run()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("up", help="run router, learner, sim workers and evaluator locally (embedded cluster)",
                              description="Starts the distributed run on this machine, shows one live progress "
                                          "line, stops at --steps or on Ctrl-C (the learner checkpoints) and prints "
                                          "the final evaluation table. Children log to RUN_DIR/logs/<name>.log.")
    p.add_argument("--preset", default="tiny", help="tiny (small nets; generates data/tiny if missing), heldout "
                   "(the held-out-scene benchmark: small nets, SoundSpaces inputs, data/heldout) or paper")
    p.add_argument("--variant", default="saavn:PVC", help="avn, saavn:P|V|C|PVC[,V=0.1,C=person6], idl, sa-mdp")
    p.add_argument("--workers", type=int, default=2, help="sim worker processes on this machine (default 2)")
    p.add_argument("--remote-workers", type=int, default=0, metavar="N",
                   help="sim workers that join from other machines (needs --listen): synchronous pacing waits for "
                        "their chunks too; --workers may then be 0")
    p.add_argument("--steps", type=int, required=True, help="environment steps to train")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--data-root", default=None, help="SoundSpaces tree (default data/<preset>, generated if missing)")
    p.add_argument("--num-envs", type=int, default=None,
                   help="environments per worker (default: the preset's num_envs split over the workers)")
    p.add_argument("--config", default=None, help="YAML/TOML/JSON config file (ClusterConfig keys)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set ppo.lr=5e-4 --set dist.max_policy_lag=2 (repeatable)")
    p.add_argument("--eval-every", type=int, default=5, help="evaluate every E weight versions (val split)")
    p.add_argument("--eval-episodes", type=int, default=8, help="episodes per evaluation environment")
    p.add_argument("--eval-envs", default=None, help="the evaluator's periodic environments, e.g. clean (default: "
                   "clean and the attacked ones; the final test table always has them all); best.pt is chosen by "
                   "clean SPL on the val split")
    p.add_argument("--no-final-eval", action="store_true", help="skip the final test-split evaluation")
    p.add_argument("--device", default="auto", help="learner device: auto (CUDA when present), cpu, cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-id", default=None, help="bus run id (default: from the --out directory name)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--actor-nice", type=int, default=10,
                   help="niceness added to sim workers and the evaluator so the learner keeps its core (0 = off)")
    p.add_argument("--pin-cpus", action="store_true",
                   help="pin the learner to one CPU and the other children to the rest (for many-core hosts; "
                        "no gain measured on 2 CPUs; needs >= 2 CPUs)")
    p.add_argument("--make-data", action="store_true",
                   help="generate the data preset at --data-root when it is missing or incomplete")
    p.add_argument("--restart-budget", type=int, default=5,
                   help="restarts per child after a crash (backoff 1 s ... 30 s) before the run fails (default 5)")
    p.add_argument("--listen", default=None, metavar="HOST:PORT",
                   help="also expose the router at HOST:PORT (an address other machines reach) and write "
                        "RUN_DIR/join.json for `saavn join` there (mutual TLS; the bundle holds the worker key)")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP, no certificates or access control (default: mutual TLS with the run's own "
                        "throwaway CA in RUN_DIR/certs and the router's deny-by-default access list)")
    p.set_defaults(func=_up)
