"""A sim worker's life as the learner knows it: the token the learner's ``join`` queryable granted, and the
chunk sequence numbers within it (0, 1, 2 ...). A new life begins at start and whenever the worker follows a new
learner epoch (a restarted learner knows none of the old tokens). See ``services/learner/lives.py``."""

from __future__ import annotations

import logging
import threading

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus

log = logging.getLogger("saavn.sim_worker")


class WorkerLife:
    """The current grant (None until joined) and the next sequence number in it."""

    def __init__(self, bus: RunBus, worker_id: str, stop: threading.Event) -> None:
        self.bus, self.worker_id, self.stop = bus, worker_id, stop
        self.grant: wire.JoinGrant | None = None
        self.seq = 0
        self.lives = 0

    def end(self) -> None:
        """The learner this life belonged to is gone (a new epoch): the next chunk joins again."""
        self.grant = None

    def ensure(self, timeout_s: float = 2.0) -> bool:
        """Joined (asking the learner when not yet) → True; False when the learner did not answer in time."""
        if self.grant is not None:
            return True
        data = self.bus.request_join(wire.JoinRequest(run_id=self.bus.run_id, worker_id=self.worker_id), timeout_s)
        if data is None:
            return False
        try:
            grant = wire.decode(data, wire.JoinGrant, run_id=self.bus.run_id)
        except wire.WireError as exc:
            log.warning("worker %s: the learner's join grant was refused: %s", self.worker_id, exc)
            return False
        self.grant, self.seq = grant, 0
        self.lives += 1
        log.info("worker %s: joined the learner (epoch %d), life %d", self.worker_id, grant.epoch, self.lives)
        return True

    def stamp(self, chunk: wire.TrajectoryChunk) -> wire.TrajectoryChunk:
        """Give the chunk this life's token and next sequence number."""
        assert self.grant is not None
        chunk.token, chunk.seq = self.grant.token, self.seq
        self.seq += 1
        return chunk
