"""One worker cannot silence another (issue 22): chunks belong to worker *lives* the learner granted at join
(services/learner/lives.py). A chunk under a real worker's id with seq 2**62 — with no token, or with the
forger's own — is refused and counted and the real worker's chunks keep being trained on; a worker restarted with
the same --id is a new life whose sequence starts at 0; the 30 s stall line names duplicates."""

import dataclasses

from saavn_common.bus import wire
from saavn_common.telemetry import LearnerMetrics
from services.learner.learner import ChunkIngest, WorkerRoster
from services.learner.lives import WorkerLives

from test_learner_assembly import _roll, _sample, _setup

FORGED_SEQ = 2 ** 62


def _join(lives: WorkerLives, worker_id: str) -> str:
    data = lives.grant(wire.encode(wire.JoinRequest(run_id="r1", worker_id=worker_id)))
    return wire.decode(data, wire.JoinGrant, run_id="r1").token


def _ingest(lives: WorkerLives) -> tuple[ChunkIngest, LearnerMetrics]:
    m = LearnerMetrics("r1", "learner")
    return ChunkIngest(_SPEC[0], "r1", m, maxsize=8, max_lag=1, stale="drop", lives=lives), m


_SPEC: list = []


def _chunks():
    venv, models, actor, storage, spec = _setup()
    _SPEC[:] = [spec]
    _, chunk = _roll(actor, storage, models, 0)
    return chunk


def _as(chunk: wire.TrajectoryChunk, token: str, seq: int, worker_id: str = "w1") -> bytes:
    return dataclasses.replace(chunk, token=token, seq=seq, worker_id=worker_id).encode()


def test_a_forged_seq_2_62_chunk_under_a_real_workers_id_is_refused_and_the_worker_trains_on():
    chunk = _chunks()
    lives = WorkerLives("r1", epoch=0, max_gap=1000)
    real = _join(lives, "w1")
    ing, m = _ingest(lives)
    assert ing.accept(_as(chunk, real, 0), 0) is not None
    assert ing.accept(_as(chunk, "", FORGED_SEQ), 0) is None                 # no token: not a granted life
    assert ing.accept(_as(chunk, "0" * 32, FORGED_SEQ), 0) is None           # a guessed token
    forger = _join(lives, "w1")                                              # the forger joins under the same id
    assert ing.accept(_as(chunk, forger, FORGED_SEQ), 0) is None             # its own life: a jump, refused
    assert ing.accept(_as(chunk, forger, 0), 0) is not None                  # ... and never adopted
    for seq in (1, 2, 3):                                                    # the real worker is not silenced
        assert ing.accept(_as(chunk, real, seq), 0) is not None
    assert ing.rejected == {"unknown_life": 2, "seq_jump": 1}
    assert ing.stale_counts["duplicate"] == 0
    assert _sample(m, "saavn_learner_chunks_rejected_total", reason="seq_jump") == 1
    assert _sample(m, "saavn_learner_chunks_rejected_total", reason="unknown_life") == 2


def test_a_token_granted_to_another_worker_id_does_not_fit():
    chunk = _chunks()
    lives = WorkerLives("r1", epoch=0)
    other = _join(lives, "w2")
    ing, _ = _ingest(lives)
    assert ing.accept(_as(chunk, other, 0, worker_id="w1"), 0) is None
    assert ing.rejected == {"unknown_life": 1}


def test_a_worker_restarted_with_the_same_id_is_a_new_life_and_its_chunks_count():
    chunk = _chunks()
    lives = WorkerLives("r1", epoch=0)
    ing, _ = _ingest(lives)
    first = _join(lives, "w1")
    for seq in range(40):
        assert ing.accept(_as(chunk, first, seq), 0) is not None
    second = _join(lives, "w1")                                              # kill -9, restarted with --id w1
    for seq in range(3):
        assert ing.accept(_as(chunk, second, seq), 0) is not None
    assert ing.stale_counts["duplicate"] == 0
    assert ing.accept(_as(chunk, second, 2), 0) is None                      # a re-delivery still counts once
    assert ing.stale_counts["duplicate"] == 1


def test_the_lives_table_is_bounded_and_forgets_idle_grants_first():
    chunk = _chunks()
    lives = WorkerLives("r1", epoch=0, max_lives=4)
    ing, _ = _ingest(lives)
    real = _join(lives, "w1")
    for i in range(3):
        _join(lives, f"flood{i}")
    assert ing.accept(_as(chunk, real, 0), 0) is not None                   # used: most recent
    for i in range(3, 10):
        _join(lives, f"flood{i}")
    assert ing.accept(_as(chunk, real, 1), 0) is None                       # 7 more joins than room: evicted
    assert len(lives._lives) == 4


def test_join_requests_that_do_not_decode_get_no_grant():
    lives = WorkerLives("r1", epoch=0)
    assert lives.grant(b"garbage") is None
    assert lives.grant(wire.encode(wire.JoinRequest(run_id="other", worker_id="w1"))) is None


def test_the_stall_line_names_duplicates_and_life_refusals():
    roster = WorkerRoster(LearnerMetrics("r1", "learner"), timeout_s=10.0)
    roster.on_heartbeat(wire.Heartbeat(run_id="r1", role="sim_worker", id="w1", seq=1), epoch=0, version=0)
    ing = ChunkIngest(wire.ChunkSpec(obs={}, T=1, hidden_size=1), "r1", LearnerMetrics("r1", "learner"), 4, 1,
                      "drop")
    ing.stale_counts["duplicate"] = 7
    ing.rejected.update(seq_jump=2, unknown_life=3, shape=1)
    line = roster.why_no_chunks(ing)
    assert "duplicate 7" in line and "sequence jump 2" in line and "unknown life 3" in line and "invalid 1" in line
