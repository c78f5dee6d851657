"""The sim worker's flags, declared once: its ``--help``, its parsed options and the command line that starts it
(``saavn up``, deploy/) all come from :class:`WorkerOptions` (see ``saavn_common/options.py``)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import ClassVar

from saavn_common.options import to_argv
from saavn_common.service import ServiceOptions

MODULE = "services.sim_worker"


@dataclass(kw_only=True)
class WorkerOptions(ServiceOptions):
    """One sim worker (the run's configuration itself comes from the learner over the bus)."""

    num_envs: int | None = None
    """environments K (default: the run's dist.envs_per_worker, i.e. num_envs / chunks_per_update)."""
    seed: int | None = None
    """env/torch seed (default: derived from the id, so replicas differ)."""
    max_chunks: int = 0
    """exit after this many chunks (0 = run until stopped)."""
    wait_timeout: float | None = None
    """give up after this many seconds without a learner at start-up (default: wait forever)."""
    resync_s: float = 5.0
    """waiting this long for newer weights, query the learner's weights/latest (a broadcast lost in a router
    restart, or a restarted learner) and again every resync_s; a line is logged every 30 s of waiting."""
    exit_when_done: bool = False
    """exit 0 once the learner's heartbeat says the run reached its --steps (compose: nothing else stops it)."""
    _ranges: ClassVar[dict[str, tuple]] = {**ServiceOptions._ranges, "num_envs": (1, 1024), "max_chunks": (0, None),
                                           "resync_s": (0.1, None)}

    def command(self, *bus_flags: str) -> list[str]:
        """The process command line that starts this worker."""
        return [sys.executable, "-m", MODULE, *bus_flags, *to_argv(self)]
