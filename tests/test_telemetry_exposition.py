"""Every service's metrics pass `promtool check metrics` and are served on their own port."""

from __future__ import annotations

import subprocess
import urllib.request

import pytest

from saavn_common.telemetry import (SERVICE_METRICS, EvaluatorMetrics, LearnerMetrics, WorkerMetrics,
                                        metric_names)
from saavn_common.bus.wire import REASONS

from system_tools import require_tool


def exercised() -> list:
    """One instance of each service's metrics with every family holding samples."""
    lm = LearnerMetrics(run_id="r1", instance_id="learner")
    lm.chunks_received.inc(3)
    lm.chunks_rejected.labels(reason="shape").inc()
    lm.stale_chunks.labels(action="dropped").inc()
    lm.policy_lag.observe(1)
    lm.queue_depth.set(2)
    lm.steps_received.inc(450)
    lm.record_update(0.8, 300, 5, losses={"agent": {"policy": -0.01, "value": 0.5, "entropy": 1.3, "total": 0.4}},
                     approx_kl={"agent": 0.01, "attacker": float("nan")}, clip_fraction={"agent": 0.1},
                     entropy={"agent": 1.38, "pos": 1.2})
    lm.record_train_episodes([{"spl": 0.5, "success": True, "reward": 3.0}, {"spl": 0.0, "success": False}])
    wm = WorkerMetrics(run_id="r1", instance_id="w-0")
    wm.steps_sampled.inc(150)
    wm.weight_latency.observe(0.02)
    em = EvaluatorMetrics(run_id="r1", instance_id="ev")
    em.record_result("clean", "val_telephone", 5, 10, {"spl": 0.4, "success": 0.5, "r_mean": 2.0}, 3.0)
    return [lm, wm, em]


def test_promtool_accepts_every_exposition():
    promtool = require_tool("promtool")
    for m in exercised() + [cls() for cls in SERVICE_METRICS.values()]:
        text = m.exposition()
        res = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, timeout=30)
        assert res.returncode == 0, (m.ROLE, res.stdout.decode() + res.stderr.decode())


def test_learner_metrics_content():
    lm = exercised()[0]
    text = lm.exposition().decode()
    for reason in REASONS:  # every rejection reason exists from the start (rate() is 0, not absent)
        assert f'saavn_learner_chunks_rejected_total{{reason="{reason}",run_id="r1"}}' in text
    assert 'saavn_learner_chunks_rejected_total{reason="shape",run_id="r1"} 1.0' in text
    assert 'saavn_learner_weights_version{run_id="r1"} 5.0' in text
    assert 'saavn_learner_approx_kl{player="agent",run_id="r1"} 0.01' in text
    assert 'player="attacker"' not in text.split("saavn_learner_approx_kl")[-1].split("\n# HELP")[0]
    assert 'saavn_learner_train_spl_ratio{run_id="r1"} 0.25' in text
    assert 'saavn_learner_steps_trained_total{run_id="r1"} 300.0' in text
    names = metric_names(LearnerMetrics)
    assert {"saavn_learner_policy_lag_versions", "saavn_learner_update_duration_seconds",
            "saavn_learner_queue_depth_chunks"} <= names


@pytest.mark.integration
def test_each_service_serves_its_own_registry():
    services = exercised()
    try:
        ports = [m.serve(0, "127.0.0.1") for m in services]
        assert len(set(ports)) == len(ports)
        bodies = [urllib.request.urlopen(f"http://127.0.0.1:{p}/metrics", timeout=5).read().decode() for p in ports]
        assert "saavn_learner_updates_total" in bodies[0] and "saavn_worker_" not in bodies[0]
        assert 'saavn_worker_steps_sampled_total{run_id="r1"} 150.0' in bodies[1] and "saavn_learner_" not in bodies[1]
        assert 'saavn_eval_spl_ratio{env="clean",run_id="r1",split="val_telephone"} 0.4' in bodies[2]
    finally:
        for m in services:
            m.close()


def test_every_exposed_series_carries_the_run_id_and_the_process_collector():
    from prometheus_client.parser import text_string_to_metric_families

    for m in exercised():
        fams = list(text_string_to_metric_families(m.exposition().decode()))
        samples = [s for f in fams for s in f.samples]
        assert samples and all(s.labels.get("run_id") == "r1" for s in samples), m.ROLE
        names = {f.name for f in fams}
        assert {"process_resident_memory_bytes", "process_cpu_seconds", "process_open_fds"} <= names, m.ROLE
        # saavn_service_info keeps its own run_id label (no duplicate)
        assert sum(s.name == "saavn_service_info" for s in samples) == 1


def test_workers_and_evaluators_expose_rir_counters_read_at_scrape_time():
    class FakeData:
        def rir_stats(self):
            return {"missing": 3, "cache_hits": 90, "cache_misses": 10, "synthesis_requests": 4, "sources_pending": 2}

    wm = WorkerMetrics(run_id="r1", instance_id="w-0")
    text = wm.exposition().decode()
    assert 'saavn_data_rir_missing_total{run_id="r1"} 0.0' in text   # the series exist before the data is loaded
    wm.data.watch(FakeData())
    text = wm.exposition().decode()
    for line in ('saavn_data_rir_missing_total{run_id="r1"} 3.0', 'saavn_data_rir_cache_hits_total{run_id="r1"} 90.0',
                 'saavn_data_rir_cache_misses_total{run_id="r1"} 10.0',
                 'saavn_data_rir_synthesis_requests_total{run_id="r1"} 4.0',
                 'saavn_data_rir_sources_pending{run_id="r1"} 2.0'):
        assert line in text


def test_a_cpu_learner_exposes_no_gpu_series():
    import torch

    lm = LearnerMetrics(run_id="r1")
    lm.device.watch(torch.device("cpu"))
    assert "saavn_learner_gpu" not in lm.exposition().decode()
