"""python -m services.learner --connect tcp/HOST:7447 --run-id RUN --data-root DIR --variant saavn:PVC
--steps N --out RUN_DIR [--resume] [--preset tiny] [--config FILE] [--set key=value ...]

Serves the run's configuration and the latest weights to workers and evaluators; SIGTERM (or a Control 'stop')
writes a checkpoint and exits; ``--resume`` continues version, optimiser state and RNG from RUN_DIR.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

from saavn_common import config as cfgmod
from saavn_common.bus.channels import RunBus
from saavn_common.bus.session import add_bus_args, bus_config_from_args, open_session
from saavn_common.errors import UserError
from saavn_common.run_config import ClusterConfig, build_cluster_config
from saavn_common.service import check_data_root, exit_on_user_error, setup_logging, stop_on_signals

from .learner import Learner

log = logging.getLogger("saavn.learner")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.learner", description=__doc__.splitlines()[0])
    add_bus_args(p)
    p.add_argument("--run-id", default=os.environ.get("SAAVN_RUN_ID", "default"), help="run id (bus key prefix)")
    p.add_argument("--data-root", required=True, help="SoundSpaces tree (saavn data make --preset tiny)")
    p.add_argument("--out", required=True, help="run directory (checkpoint, curve, recordings)")
    p.add_argument("--preset", default="tiny", help="tiny (small nets, fast) or paper (appendix G sizes)")
    p.add_argument("--variant", default="saavn:PVC", help="random, avn, saavn:P|V|C|PVC[,...], idl, sa-mdp")
    p.add_argument("--steps", type=int, default=None, help="environment steps to train (default 100000)")
    p.add_argument("--num-envs", type=int, default=None, help="default environments per worker (num_envs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (a fresh start when there is none yet)")
    p.add_argument("--config", default=None, help="YAML/TOML/JSON config file (ClusterConfig keys)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set dist.chunks_per_update=4 --set ppo.lr=5e-4 (repeatable)")
    p.add_argument("--metrics-port", type=int, default=None, help="Prometheus port (0 = any free port)")
    p.add_argument("--log-level", default="INFO")
    return p


def resolve_config(args: argparse.Namespace) -> ClusterConfig:
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be >= 1 (got {args.steps})")
    saved = Path(args.out) / "config.json"
    if args.resume and saved.is_file():
        cfg = cfgmod.from_dict(ClusterConfig, cfgmod.apply_overrides(json.loads(saved.read_text()), args.set))
        if args.steps is not None:
            cfg = dataclasses.replace(cfg, steps=args.steps)
        if args.variant and args.variant != cfg.variant:
            log.warning("--variant %s ignored: the resumed run trains %s", args.variant, cfg.variant)
        return cfg
    return build_cluster_config(args.preset, args.variant, args.steps or 100_000, args.set, args.seed, args.device,
                                args.num_envs, config_file=args.config)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.log_level)
    stop = stop_on_signals()

    def body() -> int:
        root = check_data_root(args.data_root)
        cfg = resolve_config(args)
        session = open_session(bus_config_from_args(args))
        bus = RunBus(session, args.run_id)
        try:
            learner = Learner(bus, cfg, root, Path(args.out), stop, metrics_port=args.metrics_port,
                              resume=args.resume, threads=args.threads)
            try:
                return learner.run()
            finally:
                learner.close()
        finally:
            bus.close()
            session.close()

    return exit_on_user_error(body)

if __name__ == "__main__":
    sys.exit(main())
