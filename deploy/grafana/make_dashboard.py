"""Writes dashboards/saavn.json (the provisioned Grafana dashboard) from the panel list below.

    python deploy/grafana/make_dashboard.py

Edit the panels here, not the JSON; tests/test_deploy.py checks the JSON is up to date and that every query
returns data from a real Prometheus scraping the services' telemetry.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run from a checkout: the registry's package
from saavn_common.env.metrics import REGISTRY  # noqa: E402

DS = {"type": "prometheus", "uid": "saavn-prometheus"}
OUT = Path(__file__).resolve().parent / "dashboards" / "saavn.json"


# Every query is scoped to the dashboard's `run` variable (the run_id label every saavn series carries) and uses
# Grafana's $__rate_interval, which widens with the zoom: the default range is a day, a week-long run reads in 7d.
RUN = 'run_id=~"$run"'
RATE = "$__rate_interval"


def sel(metric: str, extra: str = "") -> str:
    return f"{metric}{{{RUN}{', ' + extra if extra else ''}}}"


def rate(metric: str, extra: str = "") -> str:
    return f"rate({sel(metric, extra)}[{RATE}])"


def q50_95(metric: str) -> list[tuple[str, str]]:
    return [(f"histogram_quantile({q}, sum by (le) ({rate(metric + '_bucket')}))", f"p{int(q * 100)}")
            for q in (0.5, 0.95)]


def per_service(metric: str) -> str:
    # process_* of every service, one line per role and instance (roles from saavn_service_info)
    return f"{sel(metric)} * on (job, instance) group_left (role) {sel('saavn_service_info')}"


# (row title, [(panel title, unit, [(PromQL, legend)])])
ROWS: list[tuple[str, list[tuple[str, str, list[tuple[str, str]]]]]] = [
    ("Throughput", [
        ("Environment steps/s", "short", [
            (f"sum({rate('saavn_worker_steps_sampled_total')})", "sampled (workers)"),
            (f"sum({rate('saavn_learner_steps_received_total')})", "received (learner)"),
            (f"sum({rate('saavn_learner_steps_trained_total')})", "trained (learner)")]),
        ("Chunks/s", "short", [
            (f"sum({rate('saavn_learner_chunks_received_total')})", "received"),
            (f"sum by (reason) ({rate('saavn_learner_chunks_rejected_total')})", "rejected: {{reason}}"),
            (f"sum({rate('saavn_learner_queue_dropped_total')})", "dropped: queue full")]),
        ("Learner queue depth", "short", [(sel("saavn_learner_queue_depth_chunks"), "chunks waiting")]),
        ("Workers alive", "short", [
            (sel("saavn_learner_workers_alive"), "heartbeats (learner)"),
            ("count(" + sel("saavn_service_info", 'role="sim_worker"') + ")", "scraped by Prometheus"),
            (sel("saavn_learner_workers_expected"), "expected (--expect-workers)")]),
        ("Worker step / inference time", "s", [
            (f"histogram_quantile(0.5, sum by (le) ({rate('saavn_worker_env_step_duration_seconds_bucket')}))",
             "env step p50"),
            (f"histogram_quantile(0.5, sum by (le) ({rate('saavn_worker_inference_duration_seconds_bucket')}))",
             "inference p50")]),
    ]),
    ("Policy lag", [
        ("Policy lag (versions)", "short", q50_95("saavn_learner_policy_lag_versions")),
        ("Stale chunks/s", "short", [
            (f"sum by (action) ({rate('saavn_learner_stale_chunks_total')})", "{{action}}")]),
        ("Weight broadcast latency", "s", q50_95("saavn_worker_weight_latency_seconds")),
        ("Weights version", "short", [
            (sel("saavn_learner_weights_version"), "learner"),
            (f"min({sel('saavn_worker_weights_version')})", "slowest worker"),
            (sel("saavn_eval_policy_version"), "evaluator")]),
    ]),
    ("Training", [
        ("Losses", "short", [(sel("saavn_learner_loss"), "{{player}} {{term}}")]),
        ("Approx. KL", "short", [(sel("saavn_learner_approx_kl"), "{{player}}")]),
        ("Clip fraction", "percentunit", [(sel("saavn_learner_clip_fraction_ratio"), "{{player}}")]),
        ("Entropy per head", "short", [(sel("saavn_learner_entropy_nats"), "{{head}}")]),
        ("Audio units live (0: deaf agent)", "percentunit", [(sel("saavn_learner_audio_live_ratio"), "agent")]),
        ("Update time", "s", q50_95("saavn_learner_update_duration_seconds")),
        ("Training episodes (0-1)", "ratio", [
            (sel("saavn_learner_train_spl_ratio"), "SPL"), (sel("saavn_learner_train_success_ratio"), "SR")]),
    ]),
    # one panel per exported metric of the registry (saavn_common/env/metrics.py)
    ("Evaluation", [(m.panel[0], m.panel[1], [(sel(f"saavn_eval_{m.prometheus}"), "{{env}} ({{split}})")])
                    for m in REGISTRY if m.prometheus and m.panel]),
    ("Health (days)", [
        ("Checkpoint age", "s", [
            (f"time() - ({sel('saavn_learner_last_checkpoint_timestamp_seconds')} > 0)", "since the last checkpoint")]),
        ("Disk free under the run directory", "bytes", [(sel("saavn_learner_disk_free_bytes"), "free")]),
        ("Process RSS", "bytes", [(per_service("process_resident_memory_bytes"), "{{role}} {{instance}}")]),
        ("Process CPU (cores)", "short", [
            (f"{rate('process_cpu_seconds_total')} * on (job, instance) group_left (role) "
             f"{sel('saavn_service_info')}", "{{role}} {{instance}}")]),
        ("Open file descriptors", "short", [(per_service("process_open_fds"), "{{role}} {{instance}}")]),
        ("Missing RIRs/s (played as silence)", "short", [
            (f"sum by (job) ({rate('saavn_data_rir_missing_total')})", "{{job}}")]),
        ("RIR cache hit rate", "percentunit", [
            (f"sum by (job) ({rate('saavn_data_rir_cache_hits_total')}) / clamp_min(sum by (job) "
             f"({rate('saavn_data_rir_cache_hits_total')}) + sum by (job) ({rate('saavn_data_rir_cache_misses_total')}),"
             f" 1e-9)", "{{job}}")]),
        ("RIR synthesis (lazy trees)", "short", [
            (f"sum({sel('saavn_data_rir_sources_pending')})", "sources pending"),
            (f"sum({rate('saavn_data_rir_synthesis_requests_total')})", "requests/s")]),
    ]),
    ("GPU (learner on CUDA)", [
        ("GPU utilisation", "percentunit", [(sel("saavn_learner_gpu_utilization_ratio"), "utilisation")]),
        ("GPU memory", "bytes", [
            (sel("saavn_learner_gpu_memory_allocated_bytes"), "allocated (tensors)"),
            (sel("saavn_learner_gpu_memory_reserved_bytes"), "reserved (torch cache)"),
            (sel("saavn_learner_gpu_memory_used_bytes"), "used (whole GPU)"),
            (sel("saavn_learner_gpu_memory_total_bytes"), "total")]),
    ]),
]
# panels that only have data on a CUDA learner (the tests that want data from every panel leave them out)
CUDA_ONLY_ROWS = {"GPU (learner on CUDA)"}

RUN_VARIABLE = {
    "name": "run", "label": "run", "type": "query", "datasource": DS, "refresh": 2, "includeAll": False,
    "multi": False, "query": {"query": "label_values(saavn_service_info, run_id)", "refId": "run"},
    "definition": "label_values(saavn_service_info, run_id)", "sort": 1,
}


def queries(run_id: str, rate_window: str = "1m", cuda: bool = False) -> list[tuple[str, str]]:
    """(panel title, PromQL) of every panel with the variables filled in as Grafana would for one run (tests query
    Prometheus directly with these)."""
    out = []
    for row, items in ROWS:
        if row in CUDA_ONLY_ROWS and not cuda:
            continue
        for title, _unit, targets in items:
            for expr, _legend in targets:
                out.append((title, expr.replace("$run", run_id).replace("$__rate_interval", rate_window)))
    return out


def panel(pid: int, title: str, unit: str, targets: list[tuple[str, str]], x: int, y: int) -> dict:
    return {
        "id": pid, "type": "timeseries", "title": title, "datasource": DS,
        "gridPos": {"h": 8, "w": 8, "x": x, "y": y},
        "fieldConfig": {"defaults": {"unit": unit, "custom": {"lineWidth": 1, "fillOpacity": 0}}, "overrides": []},
        "options": {"legend": {"displayMode": "list", "placement": "bottom"}, "tooltip": {"mode": "multi"}},
        "targets": [{"refId": chr(ord("A") + i), "datasource": DS, "expr": expr, "legendFormat": legend}
                    for i, (expr, legend) in enumerate(targets)],
    }


def dashboard() -> dict:
    panels, pid, y = [], 1, 0
    for row, items in ROWS:
        panels.append({"id": pid, "type": "row", "title": row, "collapsed": False,
                       "gridPos": {"h": 1, "w": 24, "x": 0, "y": y}, "panels": []})
        pid, y = pid + 1, y + 1
        for i, (title, unit, targets) in enumerate(items):
            panels.append(panel(pid, title, unit, targets, x=8 * (i % 3), y=y + 8 * (i // 3)))
            pid += 1
        y += 8 * ((len(items) + 2) // 3)
    return {"uid": "saavn-run", "title": "saavn", "tags": ["saavn"], "timezone": "browser", "schemaVersion": 39,
            "version": 1, "editable": True, "refresh": "1m", "time": {"from": "now-24h", "to": "now"},
            "templating": {"list": [RUN_VARIABLE]}, "annotations": {"list": []}, "panels": panels}


def render() -> str:
    return json.dumps(dashboard(), indent=2) + "\n"


if __name__ == "__main__":
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_name(f".{OUT.name}.tmp")  # temp + rename: Grafana reloads the file while it runs
    tmp.write_text(render())
    os.replace(tmp, OUT)
    print(f"wrote {OUT}")
