"""python -m services.learner --connect tcp/HOST:7447 --run-id RUN --data-root DIR --variant saavn:PVC
--steps N --out RUN_DIR [--resume] [--preset tiny] [--config FILE] [--set key=value ...]

Serves the run's configuration and the latest weights to workers and evaluators; SIGTERM (or a Control 'stop')
writes a checkpoint and exits; ``--resume`` continues version, optimiser state and RNG from RUN_DIR.
"""

from __future__ import annotations

import sys

from saavn_common.service import service_main

from .learner import Learner
from .options import LearnerOptions


def main(argv: list[str] | None = None) -> int:
    return service_main(LearnerOptions, Learner, argv, prog="python -m services.learner", doc=__doc__,
                        role="learner")


if __name__ == "__main__":
    sys.exit(main())
