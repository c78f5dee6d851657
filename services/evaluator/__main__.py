"""``python -m services.evaluator``: score weight versions of a run in the clean and attacked environments.

    python -m services.evaluator --connect tcp/ROUTER:7447 --run-id RUN --data-root data/tiny --out runs/RUN \
        [--every E] [--episodes N] [--split val_telephone] [--envs clean,P_fix,...,learned] [--once]

The run's configuration (variant, networks, env) comes from the learner's ``config`` queryable; the latest
weights from its ``weights/latest`` queryable, then every broadcast version. ``--once`` evaluates the latest
version and exits (0 on success). Control messages: ``eval`` (args: split, envs, episodes) evaluates the
current version on demand (e.g. on the test split), ``stop`` ends the service.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

import torch

from saavn_common.bus.channels import RunBus
from saavn_common.bus.keys import check_id
from saavn_common.bus.session import add_bus_args, bus_config_from_args, open_session
from saavn_common.bus.telemetry import EvaluatorMetrics
from saavn_common.errors import ConfigError, UserError
from saavn_common.device import resolve_device
from saavn_common.service import exit_on_user_error, fetch_run_config, setup_logging, stop_on_signals

from .envs import DEFAULT_ENVS, parse_env_names
from .runspec import RunSpec
from .service import Evaluator, EvaluatorOptions

log = logging.getLogger("saavn.evaluator")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.evaluator", description=__doc__.splitlines()[0])
    add_bus_args(p)
    p.add_argument("--run-id", required=True, help="the run to follow (key chunk under saavn/)")
    p.add_argument("--data-root", required=True, type=Path, help="SoundSpaces data root (e.g. data/tiny)")
    p.add_argument("--dataset", default=None, help="dataset folder (default: the run config's, e.g. mp3d)")
    p.add_argument("--out", required=True, type=Path, help="run directory: writes eval/ and recordings/ there")
    p.add_argument("--metrics-port", type=int, default=9103, help="Prometheus port (0 = any free port, -1 = off)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N or auto")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--every", type=int, default=1, metavar="E", help="evaluate every E weight versions")
    p.add_argument("--episodes", type=int, default=50, metavar="N", help="episodes per environment")
    p.add_argument("--num-envs", type=int, default=4, help="parallel environments per evaluation")
    p.add_argument("--split", default=None, help="episode split (default: the val split of the training data)")
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS),
                   help="comma list of clean, learned, X_fix, X_random (X ⊆ PVC); default %(default)s")
    p.add_argument("--record", type=int, default=2, metavar="K",
                   help="full episodes per env and version recorded to MCAP (0 = none)")
    p.add_argument("--once", action="store_true", help="evaluate the latest weights once and exit")
    p.add_argument("--wait-s", type=float, default=60.0,
                   help="--once: how long to wait for the learner's config and weights")
    p.add_argument("--exit-when-done", action="store_true",
                   help="once the learner says the run reached its --steps, evaluate its last version (when due) "
                        "and exit 0 (default: follow until stopped)")
    p.add_argument("--table-rows", type=int, default=20, help="newest versions shown in eval/table.md")
    p.add_argument("--id", default="", help="instance id (default evaluator-<host>-<pid>)")
    p.add_argument("--log-level", default="INFO")
    return p


def options(args: argparse.Namespace) -> EvaluatorOptions:
    for name, lo in (("every", 1), ("episodes", 1), ("num_envs", 1), ("record", 0), ("table_rows", 1),
                     ("threads", 1)):
        if getattr(args, name) < lo:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= {lo}")
    check_id(args.run_id, "--run-id")
    if args.id:
        check_id(args.id, "--id")
    return EvaluatorOptions(run_id=args.run_id, data_root=args.data_root, out=args.out,
                            envs=parse_env_names(args.envs), split=args.split, every=args.every,
                            episodes=args.episodes, num_envs=args.num_envs, device=resolve_device(args.device),
                            record=args.record, dataset=args.dataset, table_rows=args.table_rows, instance_id=args.id)


def run(args: argparse.Namespace) -> int:
    opts = options(args)
    torch.set_num_threads(args.threads)
    stop = stop_on_signals()
    session = open_session(bus_config_from_args(args))
    bus = RunBus(session, opts.run_id)
    metrics = None
    try:
        if args.metrics_port >= 0:
            metrics = EvaluatorMetrics(run_id=opts.run_id, instance_id=args.id or "")
            metrics.serve(args.metrics_port)
        spec = acquire_spec(bus, args.wait_s if args.once else None, stop)
        if spec is None:
            return 0  # stopped while waiting
        ev = Evaluator(opts, bus, spec, metrics)
        if args.once:
            data = bus.fetch_latest_weights(timeout_s=args.wait_s)
            if data is None:
                raise UserError(f"no weights served for run {opts.run_id} within {args.wait_s:g} s")
            ev.once(data)
            return 0
        stop_watch = threading.Thread(target=lambda: (stop.wait(), ev.request_stop()), daemon=True)
        stop_watch.start()
        bus.subscribe_control(ev.on_control)
        bus.subscribe_weights(ev.on_weights)
        if args.exit_when_done:
            bus.subscribe_heartbeats(ev.on_heartbeat)
        ev.offer(bus.fetch_latest_weights(timeout_s=2.0))  # a late joiner starts from the current version
        log.info("evaluator %s following run %s: split %s, envs %s, every %d version(s), %d episodes",
                 ev.id, opts.run_id, ev.split, ",".join(e.name for e in ev.eval_envs), opts.every, opts.episodes)
        ev.follow()
        return 0
    finally:
        bus.close()
        if metrics is not None:
            metrics.close()
        session.close()


def acquire_spec(bus: RunBus, wait_s: float | None, stop: threading.Event) -> RunSpec | None:
    """The run's configuration from the learner's config queryable; ``wait_s`` None waits until stopped (None
    returned). UserError when nothing answers in time."""
    cfg = fetch_run_config(bus, stop, timeout_s=wait_s)
    return None if cfg is None else RunSpec.from_config(cfg)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    return exit_on_user_error(lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
