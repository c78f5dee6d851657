"""A hostile peer holding the run's sim_worker certificate (tests/test_faults_lives.py): a real SimWorker that
sends one chunk under another worker's ``--id`` with sequence number 2**62 — with its own joined life's token
(``--forge own-life``) or with none (``--forge no-token``) — then exits.

    python tests/forger.py --connect tcp/... --run-id R --data-root D --id VICTIM --max-chunks 1 --forge own-life
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from saavn_common.service import service_main  # noqa: E402
from services.sim_worker.options import WorkerOptions  # noqa: E402
from services.sim_worker.worker import SimWorker  # noqa: E402

FORGED_SEQ = 2 ** 62


def forger(mode: str):
    class Forger(SimWorker):
        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            stamp = self.life.stamp

            def forged(chunk):
                chunk = stamp(chunk)
                chunk.seq = FORGED_SEQ
                if mode == "no-token":
                    chunk.token = ""
                return chunk
            self.life.stamp = forged
    return Forger


if __name__ == "__main__":
    argv = sys.argv[1:]
    i = argv.index("--forge")
    mode = argv[i + 1]
    del argv[i:i + 2]
    sys.exit(service_main(WorkerOptions, forger(mode), argv, prog="forger", doc=__doc__, role="sim_worker"))
