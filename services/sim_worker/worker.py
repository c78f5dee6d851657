"""The sim worker's loop: get the run's config and latest weights from the learner, then sample T-step chunks.

Weights arrive on a zenoh thread and only the newest is kept (a slot, not a queue); they are loaded between
chunks, so every chunk is sampled by exactly one policy version.
"""

from __future__ import annotations

import logging
import threading
import time
import zlib
import torch

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.telemetry import WorkerMetrics
from saavn_common.device import resolve_device
from saavn_common.rl.parts import RunParts
from saavn_common.rl.trajectory import RolloutStorage
from saavn_common.service import Inbox, Service, fetch_run_config, wait_for

from .life import WorkerLife
from .options import WorkerOptions

log = logging.getLogger("saavn.sim_worker")


class _TimedEnv:
    """The vector env with its step() wall time observed (the rest of a rollout step is inference)."""

    def __init__(self, venv, hist) -> None:
        self._venv, self._hist, self.seconds = venv, hist, 0.0

    def step(self, *a):
        t = time.perf_counter()
        out = self._venv.step(*a)
        dt = time.perf_counter() - t
        self.seconds += dt
        self._hist.observe(dt)
        return out

    def __getattr__(self, name):
        return getattr(self._venv, name)


class SimWorker(Service):
    """Samples T-step chunks with the newest weights; stateless (config and weights come from the learner)."""

    ROLE = "sim_worker"

    def __init__(self, bus: RunBus, opts: WorkerOptions, stop: threading.Event) -> None:
        super().__init__(bus, opts, stop, WorkerMetrics)
        self.opts: WorkerOptions = opts
        self.version, self.seq = -1, 0
        self.epoch = 0  # the learner epoch of the loaded weights (wire.Weights.epoch)
        self.resent = 0  # extra chunks sampled because the learner stayed at our version (chunks lost in transit)
        self.steps = 0
        self.paused = threading.Event()
        self.inbox = Inbox()  # weights payloads from the zenoh thread, decoded between chunks on the main thread
        self._weights_arrived = threading.Event()
        self.life = WorkerLife(bus, self.id, stop)  # the learner's grant: chunks carry its token and sequence
        self.load_latency: list[float] = []
        self.recv_latency: list[float] = []
        if opts.exit_when_done:
            bus.subscribe_heartbeats(self._on_heartbeat)

    # -------------------------------------------------------------------------------------------- bus callbacks
    def heartbeat_fields(self) -> dict:
        return {"status": self.status, "policy_version": self.version, "epoch": self.epoch, "steps": self.steps,
                "counters": {"chunks": self.seq, "envs": getattr(self, "K", 0), "resent": self.resent}}

    def on_command(self, ctl: wire.Control) -> None:
        super().on_command(ctl)
        if ctl.command == "pause":
            self.paused.set()
        elif ctl.command == "resume":
            self.paused.clear()

    def _on_heartbeat(self, _key: str, payload: bytes) -> None:
        """--exit-when-done: the learner's heartbeat says ``done`` once it reached its --steps, and this worker's
        part is over too (exit 0, so a restart policy `on-failure` leaves it stopped)."""
        hb = self.decode(payload, wire.Heartbeat, "heartbeat")
        if hb is not None and hb.role == "learner" and hb.done and not self.stop.is_set():
            log.info("worker %s: the learner reached the run's step target; stopping", self.id)
            self.stop.set()

    def _on_weights(self, _key: str, payload: bytes) -> None:
        self.inbox.put(payload)
        self._weights_arrived.set()

    # -------------------------------------------------------------------------------------------- set-up
    def setup(self) -> bool:
        from saavn_common.data import SoundSpacesData

        cfg = fetch_run_config(self.bus, self.stop, self.opts.wait_timeout)
        if cfg is None:
            return False
        self.cfg = cfg
        self.adopt_heartbeat(cfg)
        self.device = resolve_device(self.opts.device)
        seed = self.opts.seed if self.opts.seed is not None else zlib.crc32(self.id.encode()) & 0x7FFFFFFF
        torch.manual_seed(seed)
        self.K = self.opts.num_envs or cfg.worker_envs()
        data = SoundSpacesData(self.opts.data_root, cfg.dataset, missing_rirs=cfg.missing_rirs)
        self.metrics.data.watch(data)  # missing RIRs, cache hits/misses, lazy synthesis on /metrics
        self.parts = parts = RunParts.build(cfg, data, self.device, num_envs=self.K, seed=seed)
        self.venv = _TimedEnv(parts.venv, self.metrics.env_step)
        self.agent, self.attacker = parts.agent, parts.attacker
        self.template = parts.weights_template
        self.actor = parts.actor(self.venv, sa_seed=seed)
        self.storage = RolloutStorage(parts.chunk_spec(), self.K)
        self.publisher = self.bus.chunk_publisher(self.id)
        self.bus.subscribe_weights(self._on_weights)
        self.status = "waiting_weights"
        first = wait_for(self.bus.fetch_latest_weights, "weights", self.stop, self.opts.wait_timeout,
                         run_id=self.bus.run_id)
        if first is None:
            return False
        self.inbox.put_if_empty(first)  # a broadcast that raced the query may already be newer
        self._swap_weights()
        self.actor.restart(seed)
        log.info("worker %s: %d envs of %s (%s), T=%d, policy version %d", self.id, self.K, cfg.train_split,
                 cfg.variant, cfg.ppo.num_steps, self.version)
        self.status = "running"
        return True

    def _swap_weights(self) -> None:
        for payload, arrived in self.inbox.take():  # newest first: load the newest valid one
            w = self.decode(payload, wire.Weights, "weights", template=self.template)
            if w is not None:
                break
        else:
            return
        if not w.newer(self.epoch, self.version):
            return
        if self.epoch and w.epoch != self.epoch:  # a restarted learner (maybe resumed below our version)
            log.warning("learner epoch %d -> %d: following its v%d (had v%d)", self.epoch, w.epoch, w.version,
                        self.version)
        if w.epoch != self.epoch:
            self.life.end()  # the new learner life knows none of the old tokens: join it
        self.parts.load_weights(w)
        latency = max(0.0, time.time() - w.created)
        self.load_latency.append(latency)
        if arrived:  # broadcast (not the start-up query): publish -> arrival on this worker
            self.recv_latency.append(max(0.0, arrived - w.created))
        self.metrics.weight_latency.observe(latency)
        self.metrics.weight_loads.inc()
        self.metrics.weights_version.set(w.version)
        if self.version >= 0:
            log.debug("loaded weights v%d (%.1f ms after publish)", w.version, latency * 1e3)
        self.version, self.epoch = w.version, w.epoch

    # -------------------------------------------------------------------------------------------- loop
    def loop(self) -> int:
        limit = self.cfg.dist.worker_chunks_per_version
        version, used = (self.epoch, self.version), 0  # chunks sampled with the loaded weights
        waiting_since = asked = time.monotonic()
        self._next_wait_log = 30.0
        while not self.stop.is_set():
            if self.paused.is_set():
                self.stop.wait(0.2)
                continue
            self._swap_weights()
            if (self.epoch, self.version) != version:  # a learner resumed at the same version is new weights too
                version, used = (self.epoch, self.version), 0
            if limit and used >= limit:  # enough chunks of this version in flight: wait for the update
                if self.status != "waiting_weights":
                    self.status, waiting_since, asked = "waiting_weights", time.monotonic(), time.monotonic()
                self._weights_arrived.wait(0.2)  # woken by the broadcast; the timeout re-checks stop/pause
                self._weights_arrived.clear()
                if time.monotonic() - asked > self.opts.resync_s:  # a lost broadcast (router restart) or a
                    asked = time.monotonic()                        # dead learner: ask for the latest weights
                    if self._resync(time.monotonic() - waiting_since):
                        self._swap_weights()
                        if (self.epoch, self.version) == version:  # the learner is alive, still at our version:
                            used -= 1  # the chunks it waits for were lost (router restart): send one more
                            self.resent += 1
                continue
            if not self.life.ensure():  # no grant from this learner yet: chunks without one would be refused
                self.status = "waiting_weights"
                self.stop.wait(0.5)
                continue
            self.status = "running"
            used += 1
            self.venv.seconds = 0.0
            t0 = time.perf_counter()
            episodes = self.actor.rollout(self.storage)
            T = self.storage.T
            self.metrics.inference.observe(max(0.0, time.perf_counter() - t0 - self.venv.seconds) / (T + 1))
            chunk = self.life.stamp(self.storage.chunk(run_id=self.bus.run_id, worker_id=self.id,
                                                       policy_version=self.version, episodes=episodes,
                                                       policy_epoch=self.epoch))
            t1 = time.perf_counter()
            nbytes = self.publisher.put(chunk)
            self.metrics.publish.observe(time.perf_counter() - t1)
            self.seq += 1
            self.steps += T * self.K
            self.metrics.chunks_sent.inc()
            self.metrics.sent_bytes.inc(nbytes)
            self.metrics.steps_sampled.inc(T * self.K)
            self.metrics.episodes.inc(len(episodes))
            if self.opts.max_chunks and self.seq >= self.opts.max_chunks:
                break
        return 0

    def _resync(self, waited: float) -> bool:
        """Query ``weights/latest``; whatever comes is offered like a broadcast (loaded if newer). True when the
        learner answered."""
        latest = self.bus.fetch_latest_weights(timeout_s=1.0)
        if latest is not None:
            self.inbox.put_if_empty(latest)
            self._weights_arrived.set()
        if waited >= self._next_wait_log:
            self._next_wait_log = waited + 30.0
            log.warning("worker %s: no weights newer than v%d (epoch %d) for %.0f s%s", self.id, self.version,
                        self.epoch, waited, "" if latest is not None else "; the learner does not answer")
        elif waited < self.opts.resync_s * 2:
            self._next_wait_log = 30.0
        return latest is not None

    def close(self) -> None:
        super().close()
        lat = sorted(self.load_latency[1:])  # the first load is the start-up fetch, not a broadcast
        recv = sorted(self.recv_latency)
        if lat and recv:
            log.info("worker %s: %d chunks, %d steps; weights publish->arrival median %.1f ms, publish->loaded "
                     "(at the next chunk boundary) median %.1f ms over %d versions", self.id, self.seq, self.steps,
                     recv[len(recv) // 2] * 1e3, lat[len(lat) // 2] * 1e3, len(lat))

