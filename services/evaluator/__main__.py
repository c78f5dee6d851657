"""``python -m services.evaluator``: score weight versions of a run in the clean and attacked environments.

    python -m services.evaluator --connect tcp/ROUTER:7447 --run-id RUN --data-root data/tiny --out runs/RUN \
        [--every E] [--episodes N] [--split val_telephone] [--envs clean,P_fix,...,learned] [--once]

The run's configuration (variant, networks, env) comes from the learner's ``config`` queryable; the latest
weights from its ``weights/latest`` queryable, then every broadcast version. ``--once`` evaluates the latest
version and exits (0 on success). Control messages: ``eval`` (split, envs, episodes) evaluates the current
version on demand (e.g. on the test split), ``stop`` ends the service.
"""

from __future__ import annotations

import sys

from saavn_common.service import service_main

from .options import EvaluatorOptions
from .service import Evaluator


def main(argv: list[str] | None = None) -> int:
    return service_main(EvaluatorOptions, Evaluator, argv, prog="python -m services.evaluator", doc=__doc__,
                        role="evaluator")


if __name__ == "__main__":
    sys.exit(main())
