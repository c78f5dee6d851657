"""The evaluator's flags, declared once: its ``--help``, its parsed options and the command line that starts it
(``saavn up``, deploy/) all come from :class:`EvaluatorOptions` (see ``saavn_common/options.py``)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from saavn_common.options import to_argv
from saavn_common.service import ServiceOptions

from saavn_common.evaluation.envs import DEFAULT_ENVS, parse_env_names

MODULE = "services.evaluator"


@dataclass(kw_only=True)
class EvaluatorOptions(ServiceOptions):
    """One evaluator following a run's weight versions."""

    out: Path
    """run directory: eval/ (results, table, plot) and recordings/ are written there."""
    dataset: str | None = None
    """dataset folder (default: the run config's, e.g. mp3d)."""
    every: int = 1
    """evaluate every E-th weight version."""
    episodes: int = 50
    """episodes per evaluation environment."""
    num_envs: int = 4
    """parallel environments per evaluation."""
    split: str | None = None
    """episode split (default: the val split of the training data)."""
    envs: str = ",".join(DEFAULT_ENVS)
    """comma list of clean, learned, X_fix, X_random (X ⊆ PVC)."""
    record: int = 2
    """full episodes per env and version recorded to MCAP (0 = none)."""
    once: bool = False
    """evaluate the latest weights once and exit."""
    wait_s: float = 60.0
    """--once: how long to wait for the learner's config and weights."""
    exit_when_done: bool = False
    """once the learner says the run reached its --steps, evaluate its last version (when due) and exit 0."""
    table_rows: int = 20
    """newest versions shown in eval/table.md."""
    learner_wait_s: float = 20.0
    """when --out already holds the run's config.json and the learner's config queryable does not answer for this
    long (the learner is gone: a final evaluation after the run), use the run directory: config.json, and for an
    on-demand evaluation without weights from the bus, the last checkpoint.pt."""
    _ranges: ClassVar[dict[str, tuple]] = {**ServiceOptions._ranges, "every": (1, None), "episodes": (1, None),
                                           "num_envs": (1, 1024), "record": (0, None), "table_rows": (1, None),
                                           "wait_s": (0, None),
                                           "learner_wait_s": (0, None)}

    def check(self) -> None:
        super().check()
        parse_env_names(self.envs)

    def command(self, *bus_flags: str) -> list[str]:
        """The process command line that starts this evaluator."""
        return [sys.executable, "-m", MODULE, *bus_flags, *to_argv(self)]
