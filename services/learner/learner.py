"""The learner's loop: accepted chunks → ``dist.chunks_per_update`` of them → one joint PPO update → weights v+1.

Run directory (``--out``)::

    config.json         the resolved ClusterConfig (also served on the bus to workers and the evaluator)
    checkpoint.pt       nets, optimiser(s), version, epoch, steps, RNG (atomic; every dist.ckpt_every updates or
                        dist.ckpt_every_s seconds, whichever comes first, on SIGTERM / stop, and at the end)
    curve.jsonl         one row per update (steps, version, losses, training-episode SR/SPL/return), appended
    learning_curve.png  return / SR / SPL against steps
    recordings/learner-*.mcap   /train/metrics per update (Foxglove)
"""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from collections import deque
from typing import Callable

import numpy as np
import torch

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.recording import Recorder
from saavn_common.telemetry import LearnerMetrics
from saavn_common.config import to_dict
from saavn_common.device import resolve_device
from saavn_common.errors import UserError
from saavn_common.fairqueue import FairQueue
from saavn_common.ratelimit import RateLimitedLog
from saavn_common.rl.checkpoint import keep_checkpoint, rng_state, training_state, write_checkpoint
from saavn_common.rl.curve import Curve, update_row
from saavn_common.rl.networks import module_arrays
from saavn_common.rl.parts import RunParts
from saavn_common.rl.offpolicy import revalue_chunk, vtrace_chunk
from saavn_common.rl.trajectory import batch_from_chunks
from saavn_common.rl.variants import parse_variant
from saavn_common.service import Service

from .lives import WorkerLives
from .options import LearnerOptions
from .rundir import open_run_dir

log = logging.getLogger("saavn.learner")


class ChunkIngest:
    """Chunks from the bus to the update thread: ``on_payload`` (the zenoh callback) only enqueues into a bounded
    queue shared fairly between the publishing keys (a full queue drops and counts, never blocks; a peer flooding
    its key loses its own payloads, not another worker's); ``next_chunk(version)`` decodes, validates against the
    run's ChunkSpec and applies the policy-lag rule on the consumer side."""

    def __init__(self, spec: wire.ChunkSpec, run_id: str, metrics: LearnerMetrics, maxsize: int, max_lag: int,
                 stale: str, correct: Callable[[wire.TrajectoryChunk], wire.TrajectoryChunk] | None = None,
                 lives: WorkerLives | None = None) -> None:
        self.spec, self.run_id, self.m = spec, run_id, metrics
        # which worker life a chunk is from, and its sequence numbers (lives.py); without a table of granted
        # lives (in-process tests) chunks are tracked by worker id
        self.lives = lives if lives is not None else WorkerLives(run_id, 0, require_token=False)
        self.q: FairQueue[bytes] = FairQueue(maxsize)
        self.max_lag, self.stale, self.correct = max_lag, stale, correct
        self.rejected: dict[str, int] = {}
        self.stale_counts = {"dropped": 0, "corrected": 0, "other_epoch": 0, "duplicate": 0}
        self.dropped = 0
        self.warn = RateLimitedLog(log)  # a flood of garbage: one line per reason per minute (all counted)
        metrics.queue_depth.set_function(self.q.qsize)

    def on_payload(self, key: str, payload: bytes) -> None:
        self.m.chunks_received.inc()
        if not self.q.put(key.rsplit("/", 1)[-1], payload):
            self.dropped += 1
            self.m.queue_dropped.inc()

    def _stale(self, action: str) -> None:
        self.stale_counts[action] += 1
        self.m.stale_chunks.labels(action=action).inc()

    def accept(self, payload: bytes, version: int, epoch: int = 0) -> tuple[wire.TrajectoryChunk, int] | None:
        """Decode against the run's spec and apply the lag policy → (chunk, lag) or None (counted). A chunk
        sampled by another learner epoch (a previous life of this learner) is dropped as stale: its version
        numbers name weights this learner may never have had."""
        try:
            c = wire.decode(payload, wire.TrajectoryChunk, spec=self.spec, run_id=self.run_id)
        except wire.WireError as exc:
            return self._reject(exc.reason, exc.detail)
        if c.policy_epoch != epoch:
            self._stale("other_epoch")
            return None
        if not self.lives.known(c):  # no token this learner life granted to that worker: forged (or a bug)
            return self._reject("unknown_life", f"worker {c.worker_id}: no life of this learner has its token")
        lag = version - c.policy_version
        if lag < 0 or lag > self.max_lag:
            # lag < 0: sampled by a version this learner never had (a learner restarted from an older checkpoint)
            if not (self.stale in ("correct", "vtrace") and lag > 0 and self.correct is not None):
                self._stale("dropped")
                return None
            c = self.correct(c)
            self._stale("corrected")
        why = self.lives.advance(c)  # per worker life: 0, 1, 2 ...; a re-delivery or a jump is never trained on
        if why == "duplicate":
            self._stale("duplicate")
            return None
        if why is not None:
            return self._reject(why, f"worker {c.worker_id}: chunk seq {c.seq} refused ({why})")
        self.m.policy_lag.observe(max(lag, 0))
        self.m.steps_received.inc(c.steps)
        return c, lag

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.m.chunks_rejected.labels(reason=reason).inc()
        self.warn.warning(reason, "chunk rejected (%s): %s", reason, detail)
        return None

    def next_chunk(self, version: int, timeout_s: float, epoch: int = 0) -> tuple[wire.TrajectoryChunk, int] | None:
        payload = self.q.get(timeout_s)
        return None if payload is None else self.accept(payload, version, epoch)


class WorkerRoster:
    """Which sim workers are alive: joins, leaves and losses are logged and counted, and a worker on other weights
    (another learner epoch, or ahead of us after a resume) asks for a re-publish.

    Membership is zenoh's liveliness (``on_alive``): a worker's token is withdrawn the moment its session ends (a
    clean exit, kill -9, a cut link), so a loss is seen at once. The heartbeat timeout stays for what liveliness
    cannot see: a process whose session is up but which no longer works (wedged, paused by a debugger, starved),
    and it carries the worker's epoch/version for the re-publish rule."""

    def __init__(self, metrics: LearnerMetrics, timeout_s: float) -> None:
        self.m, self.timeout_s = metrics, timeout_s
        self.seen: dict[str, float] = {}
        self.alive: set[str] = set()
        self.withdrawn: dict[str, float] = {}  # ids whose token zenoh withdrew: a heartbeat still in flight is void
        self.republish = threading.Event()
        self._lock = threading.Lock()

    def on_alive(self, worker_id: str, alive: bool) -> None:
        """A worker's liveliness token appeared (history included) or was withdrawn (zenoh thread)."""
        with self._lock:
            if alive:
                self.withdrawn.pop(worker_id, None)  # the same id back with a session (a reconnect)
                return
            self.withdrawn[worker_id] = time.time()
            self.seen.pop(worker_id, None)
            if worker_id in self.alive:
                log.warning("worker %s lost: its session ended (liveliness token withdrawn)", worker_id)
                self.m.workers_lost.inc()
                self.alive.discard(worker_id)
                self.m.workers_alive.set(len(self.alive))

    def on_heartbeat(self, hb: wire.Heartbeat, epoch: int, version: int) -> None:
        with self._lock:
            if hb.id in self.withdrawn:
                return  # sent before its session ended, delivered after the token's withdrawal
            if hb.status == "stopping":
                if self.seen.pop(hb.id, None) is not None:
                    log.info("worker %s left (stopping)", hb.id)
                self.alive.discard(hb.id)
                return
            if hb.id not in self.seen:
                log.info("worker %s joined (v%d)", hb.id, hb.policy_version)
            self.seen[hb.id] = time.time()
            # (a worker that missed a broadcast re-queries weights/latest by itself, see SimWorker._resync)
            if hb.status != "starting" and (hb.epoch != epoch or hb.policy_version > version):
                self.republish.set()

    def refresh(self) -> int:
        """Re-count the live workers (logging the ones that went missing) → how many are alive: a heartbeat within
        ``timeout_s`` and no withdrawn token."""
        with self._lock:
            now = time.time()
            for d in (self.seen, self.withdrawn):
                for w in [w for w, t in d.items() if now - t > 100 * self.timeout_s]:
                    del d[w]  # long dead (a restarted worker has a new id): do not keep every id ever seen
            alive = {w for w, t in self.seen.items() if now - t < self.timeout_s}
            for w in sorted(self.alive - alive):
                if w in self.seen:
                    log.warning("worker %s missing: no heartbeat for %.0f s", w, now - self.seen[w])
                    self.m.workers_lost.inc()
            self.alive = alive
            self.m.workers_alive.set(len(alive))
            return len(alive)

    def why_no_chunks(self, ingest: ChunkIngest) -> str:
        self.refresh()
        if not self.alive:
            return "no sim worker is alive (none has sent a heartbeat within dist.worker_timeout_s)"
        st, rej = ingest.stale_counts, ingest.rejected
        life = {k: rej.get(k, 0) for k in ("unknown_life", "seq_jump")}
        return (f"{len(self.alive)} worker(s) alive ({', '.join(sorted(self.alive)[:4])}); chunks refused so far: "
                f"stale {st['dropped']}, other epoch {st['other_epoch']}, duplicate {st['duplicate']}, "
                f"unknown life {life['unknown_life']}, sequence jump {life['seq_jump']}, "
                f"invalid {sum(rej.values()) - sum(life.values())}")


def reward_bound(env_cfg, grid_size: float) -> float:
    """The largest |r_t| the env's reward can give (env/sim.py: slack + geodesic progress × scale + success bonus;
    one step moves at most one grid cell): a chunk beyond it was not sampled from this run's env."""
    return 1.01 * (abs(env_cfg.slack_reward) + grid_size * abs(env_cfg.distance_reward_scale)
                   + abs(env_cfg.success_reward)) + 1e-3


class Learner(Service):
    """Joint PPO on the workers' chunks; serves the run's config and weights; checkpoints and resumes exactly."""

    ROLE = "learner"
    FIXED_ID = "learner"  # one per run

    def __init__(self, bus: RunBus, opts: LearnerOptions, stop: threading.Event) -> None:
        from saavn_common.data import SoundSpacesData

        super().__init__(bus, opts, stop, LearnerMetrics)
        self.cfg = cfg = opts.resolve_config()
        self.out = opts.out
        for seed in (torch.manual_seed, random.seed):
            seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        self.device = resolve_device(cfg.device)
        self.metrics.device.watch(self.device)  # GPU memory / utilisation on /metrics (nothing on a CPU)
        self.metrics.workers_expected.set(opts.expect_workers)
        if not parse_variant(cfg.variant).trains:
            raise UserError("variant 'random' has nothing to train; evaluate it with `saavn train --local`")
        data = SoundSpacesData(opts.data_root, cfg.dataset, missing_rirs=cfg.missing_rirs)
        parts = RunParts.build(cfg, data, self.device)  # a one-env probe: the run's spaces
        self.variant = parts.variant
        self.agent, self.attacker, self.learned = parts.agent, parts.attacker, parts.learned
        self.T = cfg.ppo.num_steps
        self.spec = parts.chunk_spec(reward_bound=reward_bound(parts.env_cfg, data.grid_size))
        self.per_update = cfg.dist.chunks_per_update * cfg.worker_envs() * self.T  # env steps per PPO update
        self.ppo = parts.ppo_learner(total_updates=cfg.steps // self.per_update)
        self.version, self.step, self.update = 0, 0, 0
        # this learner life's epoch (wire.Weights.epoch): the start time, and above the checkpoint's, so it grows on
        # every start, also a fresh one in a run dir whose learner died before its first checkpoint
        self.epoch = int(time.time())
        self.log = Curve(self.out, f"{cfg.variant} (distributed)")
        self.episodes: deque[dict] = deque(maxlen=cfg.window)
        open_run_dir(self, opts.resume)
        self.lives = WorkerLives(bus.run_id, self.epoch, cfg.dist.max_seq_gap)
        self.ingest = ChunkIngest(self.spec, bus.run_id, self.metrics, cfg.dist.queue_chunks, cfg.dist.max_policy_lag,
                                  cfg.dist.stale_chunks, correct=self._revalue, lives=self.lives)
        self.recorder = Recorder(self.out / "recordings", "learner")
        self.roster = WorkerRoster(self.metrics, cfg.dist.worker_timeout_s)
        self.ckpt_requested = threading.Event()
        self.last_lag = 0.0
        self.warned_deaf = False
        self._last_publish = 0.0
        self.no_chunk_warn_s = 30.0
        self.t_start, self.step_start = time.time(), self.step
        self.update_seconds: list[float] = []
        self.last_save = time.monotonic()  # the timer of dist.ckpt_every_s starts with this life

    # -------------------------------------------------------------------------------------------- bus side
    def start(self, heartbeat_s: float = 1.0) -> None:
        self.bus.serve_config(wire.RunConfig(run_id=self.bus.run_id, config=json.dumps(to_dict(self.cfg))))
        self.bus.serve_latest_weights()
        self.bus.serve_join(self.lives.grant)
        self._publish()
        self.bus.subscribe_heartbeats(self._on_heartbeat)
        self.bus.watch_alive("sim_worker", self.roster.on_alive)
        self.bus.subscribe_chunks(self.ingest.on_payload)
        super().start(self.cfg.dist.heartbeat_s)

    def heartbeat_fields(self) -> dict:
        alive = self.roster.refresh()
        self.metrics.record_disk_free(self.out)
        sps = (self.step - self.step_start) / max(time.time() - self.t_start, 1e-9)
        ing = self.ingest
        return {"status": self.status, "policy_version": self.version, "epoch": self.epoch, "steps": self.step,
                "steps_target": self.cfg.steps, "done": self.step >= self.cfg.steps, "lag": self.last_lag,
                "counters": {"update": self.update, "steps_per_s": round(sps, 2), "queue": ing.q.qsize(),
                             "queue_dropped": ing.dropped, "workers_alive": alive,
                             "rejected": sum(ing.rejected.values()),
                             **{f"stale_{k}": v for k, v in ing.stale_counts.items()}}}

    def _on_heartbeat(self, _key: str, payload: bytes) -> None:
        hb = self.decode(payload, wire.Heartbeat, "heartbeat")
        if hb is not None and hb.role == "sim_worker":
            self.roster.on_heartbeat(hb, self.epoch, self.version)

    def on_command(self, ctl: wire.Control) -> None:
        super().on_command(ctl)
        if ctl.command == "checkpoint":
            self.ckpt_requested.set()

    def _publish(self) -> None:
        dtype = self.cfg.dist.weights_dtype  # module_arrays are views of the live parameters: encoded right here
        tensors = {"agent": module_arrays(self.agent, dtype)}
        if self.attacker is not None:
            tensors["attacker"] = module_arrays(self.attacker, dtype)
        self._last_publish = time.monotonic()
        data = self.bus.publish_weights(wire.Weights(run_id=self.bus.run_id, version=self.version, epoch=self.epoch,
                                                     tensors=tensors, steps=self.step, update=self.update))
        self.metrics.weights_version.set(self.version)
        self.metrics.weights_size.set(len(data))

    def _revalue(self, c: wire.TrajectoryChunk) -> wire.TrajectoryChunk:
        fix = vtrace_chunk if self.cfg.dist.stale_chunks == "vtrace" else revalue_chunk
        return fix(c, self.agent, self.attacker, self.device)

    # -------------------------------------------------------------------------------------------- training
    def loop(self) -> int:
        self.status = "running"
        pending: list[tuple[wire.TrajectoryChunk, int]] = []
        log.info("learner: run %s, %s, waiting for %d chunk(s) of T=%d per update; %d/%d steps done",
                 self.bus.run_id, self.cfg.variant, self.cfg.dist.chunks_per_update, self.T, self.step, self.cfg.steps)
        last_chunk, warned = time.monotonic(), False
        while not self.stop.is_set() and self.step < self.cfg.steps:
            if self.ckpt_requested.is_set():
                self.ckpt_requested.clear()
                self.save()
            if self.roster.republish.is_set() and time.monotonic() - self._last_publish > 2.0:
                self.roster.republish.clear()
                log.info("re-publishing v%d (epoch %d) for a worker on other weights", self.version, self.epoch)
                self._publish()
            got = self.ingest.next_chunk(self.version, 0.2, self.epoch)
            if got is None:
                if time.monotonic() - last_chunk > self.no_chunk_warn_s and not warned:
                    warned = True
                    self.metrics.stalls.inc()
                    log.warning("no usable chunk for %.0f s at v%d: %s; waiting", time.monotonic() - last_chunk,
                                self.version, self.roster.why_no_chunks(self.ingest))
                continue
            if warned:
                log.info("chunks flowing again after %.0f s", time.monotonic() - last_chunk)
            last_chunk, warned = time.monotonic(), False
            pending.append(got)
            if len(pending) >= self.cfg.dist.chunks_per_update:
                self._update([c for c, _ in pending], [lag for _, lag in pending])
                pending = []
                every_s = self.cfg.dist.ckpt_every_s  # by the clock too: a crash loses <= every_s of training
                if self.update % self.cfg.dist.ckpt_every == 0 or (
                        every_s and time.monotonic() - self.last_save >= every_s):
                    self.save()
        self.status = "stopping"
        self.save()
        return 0

    def _update(self, chunks: list[wire.TrajectoryChunk], lags: list[int]) -> None:
        t0 = time.perf_counter()
        stats = self.ppo.update(batch_from_chunks(chunks, self.learned).to(self.device))
        self.version += 1
        self.update += 1
        steps = sum(c.steps for c in chunks)
        self.step += steps
        dt = time.perf_counter() - t0
        self.update_seconds.append(dt)
        self._publish()
        eps = [e for c in chunks for e in c.episodes]
        self.episodes.extend(eps)
        self.metrics.record_train_episodes(eps)
        self.last_lag = float(np.mean(lags))
        self.metrics.record_ppo(dt, steps, self.version, stats)
        if stats.audio_live == 0.0 and not self.warned_deaf:
            self.warned_deaf = True  # once: it does not recover (alert SaavnAgentDeaf watches the gauge)
            log.warning("v%d: every unit of the agent's audio embedding is silent on this batch: the agent is deaf "
                        "and will not learn to hear again (restart with model.audio_shift or another seed)",
                        self.version)
        sps = (self.step - self.step_start) / max(time.time() - self.t_start, 1e-9)
        row = update_row(self.step, self.update, self.episodes, stats, version=self.version, steps_per_s=sps,
                         update_seconds=dt, lag=self.last_lag)
        self.log.append(row)
        self.recorder.write_metrics({**row, "steps": self.step, "workers": sorted({c.worker_id for c in chunks})})
        log.info("v%d step %d/%d  %.0f steps/s  update %.2f s  lag %.1f  return %.2f SR %.3f SPL %.3f  loss %.3f",
                 self.version, self.step, self.cfg.steps, sps, dt, self.last_lag, row["r_mean"], row["success"],
                 row["spl"], stats.loss)

    # -------------------------------------------------------------------------------------------- checkpoints
    def save(self) -> None:
        self.last_save = t0 = time.monotonic()
        write_checkpoint(self.out / "checkpoint.pt", training_state(
            self.agent, self.attacker, self.ppo, step=self.step, update=self.update, episodes=self.episodes,
            config=to_dict(self.cfg), rng=rng_state(), version=self.version, epoch=self.epoch))
        if self.cfg.dist.keep_every and self.update and self.update % self.cfg.dist.keep_every == 0:
            keep_checkpoint(self.out, self.version, self.cfg.dist.keep_max)
        self.log.plot()
        self.metrics.checkpoints.inc()
        self.metrics.checkpoint_time.set(time.time())
        log.info("checkpoint: version %d, step %d", self.version, self.step)
        self.bus.put(wire.CheckpointNote(run_id=self.bus.run_id, version=self.version, step=self.step, seconds=round(
            time.monotonic() - t0, 3), size=(self.out / "checkpoint.pt").stat().st_size))

    def close(self) -> None:
        super().close()
        self.recorder.close()
        if self.update_seconds:
            u = sorted(self.update_seconds)
            log.info("learner: %d updates, median update %.3f s, %d steps", len(u), u[len(u) // 2], self.step)
