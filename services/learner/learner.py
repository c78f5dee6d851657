"""The learner's loop: accepted chunks → ``dist.chunks_per_update`` of them → one joint PPO update → weights v+1.

Run directory (``--out``)::

    config.json         the resolved ClusterConfig (also served on the bus to workers and the evaluator)
    checkpoint.pt       nets, optimiser(s), version, epoch, steps, RNG (atomic; every dist.ckpt_every updates,
                        on SIGTERM / stop, and at the end)
    curve.jsonl         one row per update (steps, version, losses, training-episode SR/SPL/return), appended
    learning_curve.png  return / SR / SPL against steps
    recordings/learner-*.mcap   /train/metrics per update (Foxglove)
"""

from __future__ import annotations

import json
import logging
import os
import random
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from saavn_common.atomic import atomic_write_text, remove_stale_temps
from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.recording import Recorder
from saavn_common.bus.telemetry import LearnerMetrics
from saavn_common.config import to_dict
from saavn_common.errors import UserError
from saavn_common.rl.actor import build_models
from saavn_common.rl.curve import Curve
from saavn_common.rl.networks import module_arrays
from saavn_common.rl.trajectory import batch_from_chunks, chunk_spec, revalue_chunk
from saavn_common.run_config import ClusterConfig
from saavn_common.rl.ppo import BRANCHES, PPOLearner
from saavn_common.rl.sa_mdp import make_regularizer
from saavn_common.device import resolve_device
from saavn_common.rl.variants import parse_variant
from saavn_common.rl.checkpoint import (keep_checkpoint, load_model_state, model_state, read_checkpoint, rng_state,
                                         set_rng_state, write_checkpoint)
from saavn_common.service import Heartbeater, decode_control

from .ingest import ChunkIngest

log = logging.getLogger("saavn.learner")

class Learner:
    def __init__(self, bus: RunBus, cfg: ClusterConfig, data_root: Path, out: Path, stop: threading.Event,
                 metrics_port: int | None = None, resume: bool = False, threads: int = 1) -> None:
        from saavn_common.data import SoundSpacesData
        from saavn_common.env.vector import VectorEnv

        self.bus, self.cfg, self.out, self.stop = bus, cfg, Path(out), stop
        self.id = "learner"
        torch.set_num_threads(threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        random.seed(cfg.seed)
        self.device = resolve_device(cfg.device)
        self.variant = parse_variant(cfg.variant)
        if not self.variant.trains:
            raise UserError("variant 'random' has nothing to train; evaluate it with `saavn train --local`")
        data = SoundSpacesData(data_root, cfg.dataset)
        env_cfg = self.variant.env_config(cfg.env, cfg.num_attackers)
        probe = VectorEnv(data, cfg.train_split, 1, env_cfg, seed=cfg.seed)  # the run's spaces
        models = build_models(probe, cfg.model, self.device)
        self.agent, self.attacker, self.learned = models.agent, models.attacker, models.learned
        self.T = cfg.ppo.num_steps
        self.spec = chunk_spec(probe.obs_spec, probe.head_sizes, probe.num_attackers, self.T, cfg.model.hidden_size)
        per_update = cfg.dist.chunks_per_update * cfg.worker_envs() * self.T
        sa = self.variant.kind == "sa-mdp"
        self.ppo = PPOLearner(self.agent, self.attacker, cfg.ppo, mode=self.variant.learner_mode,
                              sa_regularizer=make_regularizer(cfg.ppo) if sa else None, seed=cfg.seed,
                              total_updates=max(1, cfg.steps // per_update))
        self.version, self.step, self.update = 0, 0, 0
        # this learner life's epoch (wire.Weights.epoch): the start time, and above the checkpoint's, so it grows on
        # every start, also a fresh one in a run dir whose learner died before its first checkpoint
        self.epoch = int(time.time())
        self.log = Curve(self.out, f"{cfg.variant} (distributed)")
        self.episodes: deque[dict] = deque(maxlen=cfg.window)
        self.out.mkdir(parents=True, exist_ok=True)
        stale = remove_stale_temps(self.out, ("checkpoint.pt", "curve.jsonl", "learning_curve.png", "config.json"))
        if stale:
            log.info("removed %d temp file(s) a killed learner left in %s", stale, self.out)
        ckpt = self.out / "checkpoint.pt"
        if resume and ckpt.is_file():
            self._load(ckpt)
            log.info("resumed %s at version %d, step %d (epoch %d)", self.out, self.version, self.step, self.epoch)
        elif resume:
            log.info("--resume: no checkpoint in %s yet, starting a new run", self.out)
        elif ckpt.exists():
            raise UserError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        if not (resume and ckpt.is_file()):
            self.log.start(None)
        atomic_write_text(self.out / "config.json", json.dumps(to_dict(cfg), indent=1))

        self.metrics = LearnerMetrics(bus.run_id, self.id)
        self.port = self.metrics.serve(metrics_port) if metrics_port is not None else 0
        self.ingest = ChunkIngest(self.spec, bus.run_id, self.metrics, cfg.dist.queue_chunks, cfg.dist.max_policy_lag,
                                  cfg.dist.stale_chunks, correct=self._revalue)
        self.recorder = Recorder(self.out / "recordings", "learner")
        self.workers: dict[str, float] = {}
        self._alive: set[str] = set()
        self.status = "starting"
        self.ckpt_requested = threading.Event()
        self.last_lag = 0.0
        self._republish = threading.Event()  # a peer holds weights of another epoch/version: send ours again
        self._last_publish = 0.0
        self.no_chunk_warn_s = 30.0
        self.t_start, self.step_start = time.time(), self.step
        self.update_seconds: list[float] = []

        bus.serve_config(wire.RunConfig(run_id=bus.run_id, config=json.dumps(to_dict(cfg))))
        bus.serve_latest_weights()
        self._publish()
        bus.subscribe_heartbeats(self._on_heartbeat)
        bus.subscribe_control(self._on_control)
        bus.subscribe_chunks(self.ingest.on_payload)
        self.heart = Heartbeater(bus, "learner", self.id, self._state, cfg.dist.heartbeat_s, self.port)

    # -------------------------------------------------------------------------------------------- bus side
    def _state(self) -> dict:
        now = time.time()
        alive_ids = {w for w, t in self.workers.items() if now - t < self.cfg.dist.worker_timeout_s}
        for w in sorted(self._alive - alive_ids):
            if w in self.workers:
                log.warning("worker %s missing: no heartbeat for %.0f s", w, now - self.workers[w])
                self.metrics.workers_lost.inc()
        self._alive = alive_ids
        alive = len(alive_ids)
        self.metrics.workers_alive.set(alive)
        try:
            st = os.statvfs(self.out)
            self.metrics.disk_free.set(st.f_bavail * st.f_frsize)
        except OSError:
            pass
        sps = (self.step - self.step_start) / max(now - self.t_start, 1e-9)
        return {"status": self.status, "policy_version": self.version, "epoch": self.epoch, "steps": self.step,
                "steps_target": self.cfg.steps, "done": self.step >= self.cfg.steps, "lag": self.last_lag,
                "counters": {"update": self.update, "steps_per_s": round(sps, 2), "queue": self.ingest.q.qsize(),
                             "queue_dropped": self.ingest.dropped, "workers_alive": alive,
                             "rejected": sum(self.ingest.rejected.values()),
                             **{f"stale_{k}": v for k, v in self.ingest.stale_counts.items()}}}

    def _on_heartbeat(self, _key: str, payload: bytes) -> None:
        try:
            hb = wire.decode(payload, wire.Heartbeat, run_id=self.bus.run_id)
        except wire.WireError:
            return
        if hb.role == "sim_worker":
            if hb.status == "stopping":
                if self.workers.pop(hb.id, None) is not None:
                    log.info("worker %s left (stopping)", hb.id)
                self._alive.discard(hb.id)
                return
            if hb.id not in self.workers:
                log.info("worker %s joined (v%d)", hb.id, hb.policy_version)
            self.workers[hb.id] = time.time()
            epoch = hb.epoch
            # a worker on another epoch or ahead of us (we resumed from an older checkpoint): send our weights
            # again (a worker that missed a broadcast re-queries weights/latest by itself, see SimWorker._resync)
            if hb.status != "starting" and (epoch != self.epoch or hb.policy_version > self.version):
                self._republish.set()

    def _on_control(self, _key: str, payload: bytes) -> None:
        ctl = decode_control(self.bus, payload, "learner", self.id)
        if ctl is None:
            return
        if ctl.command == "stop":
            log.info("stop requested over the bus")
            self.stop.set()
        elif ctl.command == "checkpoint":
            self.ckpt_requested.set()

    def _publish(self) -> None:
        tensors = {"agent": module_arrays(self.agent)}
        if self.attacker is not None:
            tensors["attacker"] = module_arrays(self.attacker)
        self._last_publish = time.monotonic()
        w = wire.Weights(run_id=self.bus.run_id, version=self.version, epoch=self.epoch, tensors=tensors,
                         steps=self.step, update=self.update)
        data = self.bus.publish_weights(w)
        self.metrics.weights_version.set(self.version)
        self.metrics.weights_size.set(len(data))

    def _revalue(self, c: wire.TrajectoryChunk) -> wire.TrajectoryChunk:
        return revalue_chunk(c, self.agent, self.attacker, self.device)

    # -------------------------------------------------------------------------------------------- training
    def run(self) -> int:
        self.status = "running"
        pending: list[wire.TrajectoryChunk] = []
        lags: list[int] = []
        need = self.cfg.dist.chunks_per_update
        log.info("learner: run %s, %s, waiting for %d chunk(s) of T=%d per update; %d/%d steps done",
                 self.bus.run_id, self.cfg.variant, need, self.T, self.step, self.cfg.steps)
        last_chunk, warned = time.monotonic(), False
        while not self.stop.is_set() and self.step < self.cfg.steps:
            if self.ckpt_requested.is_set():
                self.ckpt_requested.clear()
                self.save()
            if self._republish.is_set() and time.monotonic() - self._last_publish > 2.0:
                self._republish.clear()
                log.info("re-publishing v%d (epoch %d) for a worker on other weights", self.version, self.epoch)
                self._publish()
            got = self.ingest.next_chunk(self.version, 0.2, self.epoch)
            if got is None:
                idle = time.monotonic() - last_chunk
                if idle > self.no_chunk_warn_s and not warned:
                    warned = True
                    self.metrics.stalls.inc()
                    log.warning("no usable chunk for %.0f s at v%d: %s; waiting", idle, self.version,
                                self._why_no_chunks())
                continue
            if warned:
                log.info("chunks flowing again after %.0f s", time.monotonic() - last_chunk)
            last_chunk, warned = time.monotonic(), False
            pending.append(got[0])
            lags.append(got[1])
            if len(pending) >= need:
                self._update(pending, lags)
                pending, lags = [], []
                if self.update % self.cfg.dist.ckpt_every == 0:
                    self.save()
        self.status = "stopping"
        self.save()
        self.heart.beat()
        return 0

    def _why_no_chunks(self) -> str:
        now = time.time()
        alive = sorted(w for w, t in self.workers.items() if now - t < self.cfg.dist.worker_timeout_s)
        if not alive:
            return "no sim worker is alive (none has sent a heartbeat within dist.worker_timeout_s)"
        st = self.ingest.stale_counts
        return (f"{len(alive)} worker(s) alive ({', '.join(alive[:4])}); chunks refused so far: stale "
                f"{st['dropped']}, other epoch {st['other_epoch']}, invalid {sum(self.ingest.rejected.values())}")

    def _update(self, chunks: list[wire.TrajectoryChunk], lags: list[int]) -> None:
        t0 = time.perf_counter()
        batch = batch_from_chunks(chunks, self.learned).to(self.device)
        stats = self.ppo.update(batch)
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
        on = [b for b in BRANCHES if f"{b}/loss" in stats]
        self.metrics.record_update(
            dt, steps, self.version,
            losses={b: {"policy": stats[f"{b}/policy_loss"], "value": stats[f"{b}/value_loss"],
                        "entropy": stats[f"{b}/entropy"], "total": stats[f"{b}/loss"]} for b in on},
            approx_kl={b: stats[f"{b}/approx_kl"] for b in on}, clip_fraction={b: stats[f"{b}/clipfrac"] for b in on},
            entropy={b: stats[f"{b}/entropy"] for b in on})
        mean = lambda k: float(np.mean([e[k] for e in self.episodes])) if self.episodes else float("nan")  # noqa: E731
        sps = (self.step - self.step_start) / max(time.time() - self.t_start, 1e-9)
        row = {"step": self.step, "update": self.update, "version": self.version, "steps_per_s": sps,
               "update_seconds": dt, "lag": self.last_lag, "return": mean("reward"), "success": mean("success"),
               "spl": mean("spl"), "episodes": len(self.episodes),
               **{k: v for k, v in stats.items() if k.endswith(("loss", "entropy", "approx_kl", "clipfrac"))}}
        self.log.append(row)
        self.recorder.write_metrics({**row, "steps": self.step, "workers": sorted({c.worker_id for c in chunks})})
        log.info("v%d step %d/%d  %.0f steps/s  update %.2f s  lag %.1f  return %.2f SR %.3f SPL %.3f  loss %.3f",
                 self.version, self.step, self.cfg.steps, sps, dt, self.last_lag, row["return"], row["success"],
                 row["spl"], stats["loss"])

    # -------------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {**model_state(self.agent, self.attacker, self.ppo), "version": self.version, "epoch": self.epoch,
                "step": self.step,
                "update": self.update, "episodes": list(self.episodes),
                "config": to_dict(self.cfg), "rng": rng_state()}

    def save(self) -> None:
        write_checkpoint(self.out / "checkpoint.pt", self.state_dict())
        if self.cfg.dist.keep_every and self.update and self.update % self.cfg.dist.keep_every == 0:
            keep_checkpoint(self.out, self.version, self.cfg.dist.keep_max)
        self.log.plot()
        self.metrics.checkpoints.inc()
        self.metrics.checkpoint_time.set(time.time())
        log.info("checkpoint: version %d, step %d", self.version, self.step)

    def _load(self, path: Path) -> None:
        st = read_checkpoint(path, self.device)
        load_model_state(st, self.agent, self.attacker, self.ppo)
        self.version, self.step, self.update = int(st["version"]), int(st["step"]), int(st["update"])
        self.epoch = max(int(st.get("epoch", 0)) + 1, self.epoch)
        self.log.start(self.update, st.get("curve"))
        self.episodes = deque(st["episodes"], maxlen=self.cfg.window)
        set_rng_state(st["rng"])

    def close(self) -> None:
        self.heart.close()
        self.recorder.close()
        self.metrics.close()
        if self.update_seconds:
            u = sorted(self.update_seconds)
            log.info("learner: %d updates, median update %.3f s, %d steps", len(u), u[len(u) // 2], self.step)
