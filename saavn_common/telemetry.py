"""Prometheus metrics of every service, each service on its own port with its own CollectorRegistry.

Names follow Prometheus conventions: ``saavn_<role>_...``, counters end in ``_total``, units in names
(``_seconds``, ``_bytes``, ``_ratio``); rates (steps/s) are ``rate()`` over the counters in PromQL, so nothing is
averaged twice. The Grafana dashboard in ``deploy/grafana`` queries exactly these names; ``METRIC_NAMES`` lists them
for the tests that keep the dashboard and this module in step.

Every exposed sample carries the service's ``run_id`` label (two runs on one router or one Prometheus stay apart on
the dashboard's ``run`` variable), and every service exposes the standard process collector (``process_*``: RSS,
CPU seconds, open fds), which the private registries would otherwise never reach.
"""

from __future__ import annotations

import logging
import math
import os
import time
from typing import Any, Iterable, Mapping

from prometheus_client import (CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, generate_latest,
                               start_http_server)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from .env.metrics import REGISTRY
from .errors import UserError
from .bus.codec import LIFE_REASONS
from .bus.wire import REASONS

log = logging.getLogger(__name__)

LAG_BUCKETS = (0, 1, 2, 3, 4, 6, 8, 12, 16, 32, 64)
FAST_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
SLOW_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0)
LOSS_TERMS = ("policy", "value", "entropy", "total")
STALE_ACTIONS = ("dropped", "corrected", "other_epoch", "duplicate")


class _WithRunId:
    """The samples of ``inner`` with a ``run_id`` label added (a label the metric already has wins): one place that
    labels every series, instead of a ``run_id`` label on each of the ~60 metric declarations."""

    def __init__(self, inner: CollectorRegistry, run_id: str) -> None:
        self.inner, self.run_id = inner, run_id

    def collect(self):
        for fam in self.inner.collect():  # fresh Metric objects per scrape: safe to relabel in place
            if self.run_id:
                fam.samples = [s._replace(labels={"run_id": self.run_id, **s.labels}) for s in fam.samples]
            yield fam


class _DataCollector:
    """RIR counters of one ``SoundSpacesData`` read at scrape time (``watch(data)``; zeros until then, so the series
    exist on every worker and evaluator from its first scrape): missing RIRs served as silence, the byte-LRU's hits
    and misses, and on a lazy tree the background synthesis requests and the sources ready."""

    def __init__(self) -> None:
        self.data = None

    def watch(self, data) -> None:
        self.data = data

    def collect(self):
        st = self.data.rir_stats() if self.data is not None else {}
        for name, doc, key in (
                ("saavn_data_rir_missing_total", "RIR files missing or empty, served as silence", "missing"),
                ("saavn_data_rir_cache_hits_total", "RIR reads served by the in-memory byte LRU", "cache_hits"),
                ("saavn_data_rir_cache_misses_total", "RIR reads that went to disk (or synthesis)", "cache_misses"),
                ("saavn_data_rir_synthesis_requests_total",
                 "Sources asked of a lazy tree's background synthesis pool (0 on a full tree)", "synthesis_requests")):
            yield CounterMetricFamily(name, doc, value=float(st.get(key, 0)))
        yield GaugeMetricFamily("saavn_data_rir_sources_pending",
                                "Sources asked of the background synthesis and not on disk yet (0 on a full tree)",
                                value=float(st.get("sources_pending", 0)))


class _DeviceCollector:
    """GPU utilisation and memory of the learner's torch device, read at scrape time; nothing on a CPU learner
    (the dashboard's GPU panels stay empty there)."""

    def __init__(self) -> None:
        self.device = None

    def watch(self, device) -> None:
        self.device = device if getattr(device, "type", None) == "cuda" else None

    def collect(self):
        if self.device is None:
            return
        import torch

        d = self.device
        free, total = torch.cuda.mem_get_info(d)
        for name, doc, value in (
                ("saavn_learner_gpu_memory_allocated_bytes", "Bytes held by torch tensors on the GPU",
                 torch.cuda.memory_allocated(d)),
                ("saavn_learner_gpu_memory_reserved_bytes", "Bytes reserved by torch's caching allocator",
                 torch.cuda.memory_reserved(d)),
                ("saavn_learner_gpu_memory_used_bytes", "Bytes in use on the whole GPU (all processes)", total - free),
                ("saavn_learner_gpu_memory_total_bytes", "GPU memory size", total)):
            yield GaugeMetricFamily(name, doc, value=float(value))
        try:  # needs NVML (nvidia-ml-py); without it the utilisation panel stays empty, memory still shows
            util = float(torch.cuda.utilization(d)) / 100.0
        except Exception:
            return
        yield GaugeMetricFamily("saavn_learner_gpu_utilization_ratio",
                                "Fraction of the last sample period a GPU kernel ran (NVML)", value=util)


class ServiceMetrics:
    """Common part: a private registry, ``saavn_service_info``, the process collector and the HTTP exposition
    (``exposed``: the registry's samples with the ``run_id`` label)."""

    ROLE = "service"

    def __init__(self, run_id: str = "", instance_id: str = "") -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        ProcessCollector(registry=self.registry)  # process_resident_memory_bytes, process_cpu_seconds_total, ...
        self.exposed = CollectorRegistry(auto_describe=False)
        self.exposed.register(_WithRunId(self.registry, run_id))
        self.run_id = run_id
        self.instance_id = instance_id or f"{self.ROLE}-{os.getpid()}"
        info = Gauge("saavn_service_info", "Service identity (value is always 1)", ["role", "run_id", "instance"],
                     registry=self.registry)
        info.labels(role=self.ROLE, run_id=run_id, instance=self.instance_id).set(1)
        Gauge("saavn_service_start_time_seconds", "Unix time the service started",
              registry=self.registry).set(time.time())
        self.messages_rejected = Counter("saavn_messages_rejected_total", "Bus messages refused on decode, by kind "
                                         "(control, weights, heartbeat) and wire.REASONS reason", ["kind", "reason"],
                                         registry=self.registry)
        self._server = None
        self.port: int | None = None

    # Small constructors so every metric lands in this service's registry.
    def counter(self, name: str, doc: str, labels: Iterable[str] = ()) -> Counter:
        return Counter(name, doc, list(labels), registry=self.registry)

    def gauge(self, name: str, doc: str, labels: Iterable[str] = ()) -> Gauge:
        return Gauge(name, doc, list(labels), registry=self.registry)

    def histogram(self, name: str, doc: str, buckets: tuple[float, ...], labels: Iterable[str] = ()) -> Histogram:
        return Histogram(name, doc, list(labels), buckets=buckets, registry=self.registry)

    def serve(self, port: int, addr: str = "127.0.0.1") -> int:
        """Start the /metrics HTTP server (port 0 picks a free one); returns the bound port."""
        try:
            self._server, _ = start_http_server(port, addr=addr, registry=self.exposed)
        except OSError as exc:
            raise UserError(f"--metrics-port {port}: cannot listen on {addr}:{port} ({exc.strerror or exc}); "
                            "choose another port (0 = any free one)") from None
        self.port = int(self._server.server_port)
        log.info("%s metrics on http://%s:%d/metrics", self.ROLE, addr, self.port)
        return self.port

    def exposition(self) -> bytes:
        return generate_latest(self.exposed)

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


GPU_METRICS = frozenset({"saavn_learner_gpu_memory_allocated_bytes", "saavn_learner_gpu_memory_reserved_bytes",
                         "saavn_learner_gpu_memory_used_bytes", "saavn_learner_gpu_memory_total_bytes",
                         "saavn_learner_gpu_utilization_ratio"})


class LearnerMetrics(ServiceMetrics):
    ROLE = "learner"
    CUDA_ONLY = GPU_METRICS  # exposed only while the learner's device is CUDA

    def __init__(self, run_id: str = "", instance_id: str = "") -> None:
        super().__init__(run_id, instance_id)
        c, g, h = self.counter, self.gauge, self.histogram
        self.chunks_received = c("saavn_learner_chunks_received_total", "Chunks that arrived on the bus")
        self.chunks_rejected = c("saavn_learner_chunks_rejected_total",
                                 "Chunks refused by validation or by their worker life (token, sequence)", ["reason"])
        for r in (*REASONS, *LIFE_REASONS):  # pre-create every label so rates exist (at 0) before the first rejection
            self.chunks_rejected.labels(reason=r)
        self.stale_chunks = c("saavn_learner_stale_chunks_total",
                              "Chunks over the max policy lag (dropped or importance-corrected) or of another learner epoch", ["action"])
        for a in STALE_ACTIONS:
            self.stale_chunks.labels(action=a)
        self.policy_lag = h("saavn_learner_policy_lag_versions",
                            "Learner version minus the chunk's policy version at batching", LAG_BUCKETS)
        self.queue_depth = g("saavn_learner_queue_depth_chunks", "Chunks waiting between bus callback and update")
        self.queue_dropped = c("saavn_learner_queue_dropped_total", "Chunks dropped because the queue was full")
        self.steps_received = c("saavn_learner_steps_received_total", "Environment steps in accepted chunks")
        self.steps_trained = c("saavn_learner_steps_trained_total", "Environment steps consumed by PPO updates")
        self.updates = c("saavn_learner_updates_total", "PPO updates done")
        self.update_duration = h("saavn_learner_update_duration_seconds", "Wall time of one PPO update", SLOW_BUCKETS)
        self.loss = g("saavn_learner_loss", "Last update's loss terms", ["player", "term"])
        self.approx_kl = g("saavn_learner_approx_kl", "Last update's approximate KL(old || new)", ["player"])
        self.clip_fraction = g("saavn_learner_clip_fraction_ratio", "Fraction of clipped PPO ratios", ["player"])
        self.entropy = g("saavn_learner_entropy_nats", "Policy entropy per action head", ["head"])
        self.audio_live = g("saavn_learner_audio_live_ratio",
                            "Fraction of the agent's audio-embedding units active on the last batch (0: deaf)")
        self.weights_version = g("saavn_learner_weights_version", "Version of the latest published weights")
        self.weights_size = g("saavn_learner_weights_size_bytes", "Size of the latest published weights message")
        self.workers_alive = g("saavn_learner_workers_alive", "Workers with a heartbeat in the liveness window")
        self.disk_free = g("saavn_learner_disk_free_bytes", "Free bytes on the file system of the run directory")
        self.workers_lost = c("saavn_learner_workers_lost_total",
                              "Workers that went missing (no heartbeat within dist.worker_timeout_s)")
        self.train_episodes = c("saavn_learner_train_episodes_total", "Training episodes finished (from chunks)")
        self.train_spl = g("saavn_learner_train_spl_ratio", "Mean SPL of the training episodes of the last batch")
        self.train_success = g("saavn_learner_train_success_ratio", "Success rate of the last batch's episodes")
        self.train_reward = g("saavn_learner_train_reward_mean", "Mean return of the last batch's episodes")
        self.checkpoints = c("saavn_learner_checkpoints_total", "Checkpoints written")
        self.checkpoint_time = g("saavn_learner_last_checkpoint_timestamp_seconds", "Unix time of the last checkpoint")
        self.stalls = c("saavn_learner_stalls_total",
                        "Times the learner went 30 s without a usable chunk (each logged once)")
        self.workers_expected = g("saavn_learner_workers_expected",
                                  "Sim workers the deployment asked for (--expect-workers; 0 = not said)")
        self.device = _DeviceCollector()
        self.registry.register(self.device)

    def record_update(self, duration_s: float, steps: int, version: int, *,
                      losses: Mapping[str, Mapping[str, float]] | None = None,
                      approx_kl: Mapping[str, float] | None = None, clip_fraction: Mapping[str, float] | None = None,
                      entropy: Mapping[str, float] | None = None) -> None:
        """One finished update: ``losses[player][term]``, ``approx_kl[player]``, ``entropy[head]``; non-finite
        values are skipped (a NaN gauge would hide the last good value on the dashboard)."""
        self.updates.inc()
        self.update_duration.observe(duration_s)
        self.steps_trained.inc(steps)
        self.weights_version.set(version)
        for player, terms in (losses or {}).items():
            for term, v in terms.items():
                if (f := _finite(v)) is not None:
                    self.loss.labels(player=player, term=term).set(f)
        for gauge, values, label in ((self.approx_kl, approx_kl, "player"), (self.clip_fraction, clip_fraction, "player"),
                                     (self.entropy, entropy, "head")):
            for k, v in (values or {}).items():
                if (f := _finite(v)) is not None:
                    gauge.labels(**{label: k}).set(f)

    def record_ppo(self, duration_s: float, steps: int, version: int, stats: Any) -> None:
        """One update from PPOLearner.update's UpdateStats (``stats.branches``: branch -> its loss terms; read by
        attribute, so the bus needs nothing of the learning code)."""
        on = stats.branches
        self.record_update(
            duration_s, steps, version,
            losses={b: {"policy": s.policy_loss, "value": s.value_loss, "entropy": s.entropy, "total": s.loss}
                    for b, s in on.items()},
            approx_kl={b: s.approx_kl for b, s in on.items()}, clip_fraction={b: s.clipfrac for b, s in on.items()},
            entropy={b: s.entropy for b, s in on.items()})
        if (f := _finite(getattr(stats, "audio_live", None))) is not None:
            self.audio_live.set(f)

    def record_disk_free(self, path: str | os.PathLike) -> None:
        try:
            st = os.statvfs(path)
        except OSError:
            return
        self.disk_free.set(st.f_bavail * st.f_frsize)

    def record_train_episodes(self, episodes: list[Mapping[str, Any]]) -> None:
        if not episodes:
            return
        self.train_episodes.inc(len(episodes))
        for gauge, key in ((self.train_spl, "spl"), (self.train_success, "success"), (self.train_reward, "reward")):
            vals = [f for e in episodes if (f := _finite(e.get(key))) is not None]
            if vals:
                gauge.set(sum(vals) / len(vals))


class WorkerMetrics(ServiceMetrics):
    ROLE = "sim_worker"

    def __init__(self, run_id: str = "", instance_id: str = "") -> None:
        super().__init__(run_id, instance_id)
        c, g, h = self.counter, self.gauge, self.histogram
        self.steps_sampled = c("saavn_worker_steps_sampled_total", "Environment steps sampled")
        self.chunks_sent = c("saavn_worker_chunks_sent_total", "Trajectory chunks published")
        self.sent_bytes = c("saavn_worker_sent_bytes_total", "Bytes of trajectory chunks published")
        self.episodes = c("saavn_worker_episodes_total", "Episodes finished")
        self.weights_version = g("saavn_worker_weights_version", "Policy version in use")
        self.weight_loads = c("saavn_worker_weight_loads_total", "Weight versions loaded")
        self.weight_latency = h("saavn_worker_weight_latency_seconds",
                                "Learner publish to loaded-in-worker latency", FAST_BUCKETS)
        self.env_step = h("saavn_worker_env_step_duration_seconds", "Wall time of one vector env step", FAST_BUCKETS)
        self.inference = h("saavn_worker_inference_duration_seconds", "Wall time of one batched forward pass",
                           FAST_BUCKETS)
        self.publish = h("saavn_worker_publish_duration_seconds", "Encode + put time of one chunk", FAST_BUCKETS)
        self.data = _DataCollector()
        self.registry.register(self.data)


class EvaluatorMetrics(ServiceMetrics):
    ROLE = "evaluator"

    def __init__(self, run_id: str = "", instance_id: str = "") -> None:
        super().__init__(run_id, instance_id)
        c, g, h = self.counter, self.gauge, self.histogram
        # one gauge per exported metric of the registry (env/metrics.py), keyed by its stored name
        self.scores = {m.key: g(f"saavn_eval_{m.prometheus}", m.doc, ["env", "split"]) for m in REGISTRY if m.prometheus}
        self.policy_version = g("saavn_eval_policy_version", "Policy version of the last evaluation")
        self.episodes = c("saavn_eval_episodes_total", "Evaluation episodes run", ["env"])
        self.runs = c("saavn_eval_runs_total", "Evaluations completed (one per env and version)")
        self.duration = h("saavn_eval_duration_seconds", "Wall time of one evaluation of one env", SLOW_BUCKETS)
        self.data = _DataCollector()
        self.registry.register(self.data)

    def record_result(self, env: str, split: str, version: int, episodes: int, metrics: Mapping[str, Any],
                      duration_s: float) -> None:
        self.policy_version.set(version)
        self.episodes.labels(env=env).inc(episodes)
        self.runs.inc()
        self.duration.observe(duration_s)
        for key, gauge in self.scores.items():
            if (f := _finite(metrics.get(key))) is not None:
                gauge.labels(env=env, split=split).set(f)


class RouterMetrics(ServiceMetrics):
    ROLE = "router"

    def __init__(self, run_id: str = "", instance_id: str = "") -> None:
        super().__init__(run_id, instance_id)
        self.transports = self.gauge("saavn_router_transports", "Zenoh sessions attached to the router")


SERVICE_METRICS: dict[str, type[ServiceMetrics]] = {
    cls.ROLE: cls for cls in (LearnerMetrics, WorkerMetrics, EvaluatorMetrics, RouterMetrics)}


def metric_names(cls: type[ServiceMetrics]) -> set[str]:
    """Exposed sample-family names of one service class (for dashboard consistency checks)."""
    reg = cls().registry
    return {m.name + ("_total" if m.type == "counter" else "") for m in reg.collect()} | getattr(cls, "CUDA_ONLY", set())
