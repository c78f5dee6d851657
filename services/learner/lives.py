"""Worker lives: who may feed the learner chunks, and in which order.

A sim worker asks the learner's ``join`` queryable for a life (at start, and whenever it follows a new learner
epoch); the learner answers with a fresh random token that only the two of them see: zenoh sends a reply to the
asker alone, and the access-control list lets no role but the learner receive ``chunks/*``. Every chunk of that
life carries the token and numbers 0, 1, 2 ... within it. So

* a peer holding the run's worker certificate cannot put chunks into another worker's life: without that life's
  token its chunk is refused (``unknown_life``) and the life's sequence numbers do not move;
* a worker restarted with the same ``--id`` is a new life with a new token: its sequence starts again at 0 and
  nothing of the old life's numbering makes its chunks "duplicates";
* a sequence number may step forward by at most ``max_gap`` (a few chunks lost in transit); a bigger jump is
  refused and counted (``seq_jump``), never adopted, so a buggy or replayed chunk cannot blind a life either.

Why not per-worker certificates with one ACL rule each: zenoh's ACL is fixed when the router starts and binds
exact common names to static keys, so every worker that may ever join (remote machines, ``--scale``) would need a
certificate and a rule before the router starts. A token handed out at join works for any fleet, with the
certificates the run already has (docs/security.md).
"""

from __future__ import annotations

import logging
import secrets
import threading
from collections import OrderedDict
from dataclasses import dataclass

from saavn_common.bus import wire

log = logging.getLogger("saavn.learner")


@dataclass
class Life:
    """One granted worker life."""

    worker_id: str
    """the label the worker joined with (its chunks' key and display name)."""
    number: int
    """how many lives this learner granted before it, plus one (for the logs)."""
    last_seq: int = -1
    """the last accepted chunk sequence number of this life (-1: none yet)."""


class WorkerLives:
    """The learner's table of granted lives (token → :class:`Life`), bounded: the least recently *used* life is
    forgotten first, so a flood of joins evicts the flooder's idle grants, not a live worker's."""

    def __init__(self, run_id: str, epoch: int, max_gap: int = 1000, max_lives: int = 4096,
                 require_token: bool = True) -> None:
        self.run_id, self.epoch, self.max_gap, self.max_lives = run_id, epoch, max_gap, max_lives
        self.require_token = require_token
        """False: chunks without a token are tracked by worker id (in-process tests feeding a ChunkIngest)."""
        self._lives: OrderedDict[str, Life] = OrderedDict()
        self._lock = threading.Lock()
        self.granted = 0

    # --- the join queryable (a zenoh thread) ----------------------------------------------------------------------
    def grant(self, payload: bytes) -> bytes | None:
        """A JoinRequest → the JoinGrant bytes of a new life (None, no reply, for a request that does not decode)."""
        try:
            req = wire.decode(payload, wire.JoinRequest, run_id=self.run_id)
        except wire.WireError as exc:
            log.debug("join request refused: %s", exc)
            return None
        token = secrets.token_hex(16)
        with self._lock:
            self.granted += 1
            self._lives[token] = Life(req.worker_id, self.granted)
            while len(self._lives) > self.max_lives:
                self._lives.popitem(last=False)
        log.info("worker %s joined: life %d", req.worker_id, self.granted)
        return wire.encode(wire.JoinGrant(run_id=self.run_id, worker_id=req.worker_id, token=token,
                                          epoch=self.epoch))

    # --- chunks (the update thread) -------------------------------------------------------------------------------
    def _life(self, c: wire.TrajectoryChunk) -> Life | None:
        if not c.token and not self.require_token:
            return self._lives.setdefault(f"id:{c.worker_id}", Life(c.worker_id, 0))
        life = self._lives.get(c.token)
        return life if life is not None and life.worker_id == c.worker_id else None

    def known(self, c: wire.TrajectoryChunk) -> bool:
        """The chunk belongs to a life this learner granted (under the id it joined with)."""
        with self._lock:
            return self._life(c) is not None

    def advance(self, c: wire.TrajectoryChunk) -> str | None:
        """Accept the chunk's sequence number into its life → None, or why not: ``duplicate`` (at or below the
        life's last one: a re-delivery), ``seq_jump`` (more than ``max_gap`` past it), ``unknown_life``."""
        with self._lock:
            life = self._life(c)
            if life is None:
                return "unknown_life"
            if c.seq <= life.last_seq:
                return "duplicate"
            if c.seq - life.last_seq > self.max_gap:
                return "seq_jump"
            life.last_seq = c.seq
            if c.token:
                self._lives.move_to_end(c.token)
            return None
