"""python -m services.sim_worker --connect tcp/HOST:7447 --run-id RUN --data-root DIR [--num-envs K]

Stateless: the run's configuration and the latest weights come from the learner over the bus, so a worker can be
started (or killed) at any time on any machine that has the data tree.
"""

from __future__ import annotations

import sys

from saavn_common.service import service_main

from .options import WorkerOptions
from .worker import SimWorker


def main(argv: list[str] | None = None) -> int:
    return service_main(WorkerOptions, SimWorker, argv, prog="python -m services.sim_worker", doc=__doc__,
                        role="sim_worker")


if __name__ == "__main__":
    sys.exit(main())
