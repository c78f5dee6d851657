"""python -m services.sim_worker --connect tcp/HOST:7447 --run-id RUN --data-root DIR [--num-envs K]

Stateless: the run's configuration and the latest weights come from the learner over the bus, so a worker can be
started (or killed) at any time on any machine that has the data tree.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from saavn_common.bus.session import add_bus_args, bus_config_from_args, open_session
from saavn_common.bus.channels import RunBus
from saavn_common.errors import UserError
from saavn_common.service import check_data_root, exit_on_user_error, instance_id, setup_logging, stop_on_signals

from .worker import SimWorker, WorkerOptions

log = logging.getLogger("saavn.sim_worker")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.sim_worker", description=__doc__.splitlines()[0])
    add_bus_args(p)
    p.add_argument("--run-id", default=os.environ.get("SAAVN_RUN_ID", "default"), help="run to join")
    p.add_argument("--data-root", required=True, help="SoundSpaces tree (the learner's dataset)")
    p.add_argument("--num-envs", type=int, default=None, help="environments K (default: the run's dist.envs_per_worker, "
                   "i.e. num_envs / chunks_per_update)")
    p.add_argument("--metrics-port", type=int, default=None, help="Prometheus port (0 = any free port)")
    p.add_argument("--device", default="cpu", help="torch device for inference (cpu by default)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--id", default=None, help="worker id (default: sim-worker-<random>)")
    p.add_argument("--seed", type=int, default=None, help="environment/sampling seed (default: from the id)")
    p.add_argument("--max-chunks", type=int, default=0, help="exit after this many chunks (0 = run until stopped)")
    p.add_argument("--wait-timeout", type=float, default=None,
                   help="give up after this many seconds without a learner (default: wait forever)")
    p.add_argument("--exit-when-done", action="store_true",
                   help="exit 0 once the learner says the run reached its --steps (default: run until stopped)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.log_level)
    stop = stop_on_signals()

    def body() -> int:
        if args.num_envs is not None and not 1 <= args.num_envs <= 1024:
            raise UserError("--num-envs must be in 1..1024")
        opts = WorkerOptions(run_id=args.run_id, worker_id=args.id or instance_id("sim_worker"),
                             data_root=check_data_root(args.data_root), num_envs=args.num_envs,
                             device=args.device, threads=args.threads, seed=args.seed, max_chunks=args.max_chunks,
                             metrics_port=args.metrics_port, wait_timeout_s=args.wait_timeout,
                             exit_when_done=args.exit_when_done)
        session = open_session(bus_config_from_args(args))
        bus = RunBus(session, args.run_id)
        worker = SimWorker(bus, opts, stop)
        try:
            return worker.run()
        finally:
            worker.close()
            bus.close()
            session.close()

    return exit_on_user_error(body)

if __name__ == "__main__":
    sys.exit(main())
