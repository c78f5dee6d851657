"""Writes dashboards/saavn.json (the provisioned Grafana dashboard) from the panel list below.

    python deploy/grafana/make_dashboard.py

Edit the panels here, not the JSON; tests/test_deploy.py checks the JSON is up to date and that every query
returns data from a real Prometheus scraping the services' telemetry.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

DS = {"type": "prometheus", "uid": "saavn-prometheus"}
OUT = Path(__file__).resolve().parent / "dashboards" / "saavn.json"


def q50_95(metric: str) -> list[tuple[str, str]]:
    return [(f"histogram_quantile({q}, sum by (le) (rate({metric}_bucket[1m])))", f"p{int(q * 100)}")
            for q in (0.5, 0.95)]


# (row title, [(panel title, unit, [(PromQL, legend)])])
ROWS: list[tuple[str, list[tuple[str, str, list[tuple[str, str]]]]]] = [
    ("Throughput", [
        ("Environment steps/s", "short", [
            ("sum(rate(saavn_worker_steps_sampled_total[1m]))", "sampled (workers)"),
            ("sum(rate(saavn_learner_steps_received_total[1m]))", "received (learner)"),
            ("sum(rate(saavn_learner_steps_trained_total[1m]))", "trained (learner)")]),
        ("Chunks/s", "short", [
            ("sum(rate(saavn_learner_chunks_received_total[1m]))", "received"),
            ("sum by (reason) (rate(saavn_learner_chunks_rejected_total[1m]))", "rejected: {{reason}}"),
            ("sum(rate(saavn_learner_queue_dropped_total[1m]))", "dropped: queue full")]),
        ("Learner queue depth", "short", [("saavn_learner_queue_depth_chunks", "chunks waiting")]),
        ("Workers alive", "short", [
            ("saavn_learner_workers_alive", "heartbeats (learner)"),
            ('count(up{job="sim_worker"} == 1)', "scraped by Prometheus")]),
        ("Worker step / inference time", "s", [
            ("histogram_quantile(0.5, sum by (le) (rate(saavn_worker_env_step_duration_seconds_bucket[1m])))",
             "env step p50"),
            ("histogram_quantile(0.5, sum by (le) (rate(saavn_worker_inference_duration_seconds_bucket[1m])))",
             "inference p50")]),
    ]),
    ("Policy lag", [
        ("Policy lag (versions)", "short", q50_95("saavn_learner_policy_lag_versions")),
        ("Stale chunks/s", "short", [
            ("sum by (action) (rate(saavn_learner_stale_chunks_total[1m]))", "{{action}}")]),
        ("Weight broadcast latency", "s", q50_95("saavn_worker_weight_latency_seconds")),
        ("Weights version", "short", [
            ("saavn_learner_weights_version", "learner"),
            ("min(saavn_worker_weights_version)", "slowest worker"),
            ("saavn_eval_policy_version", "evaluator")]),
    ]),
    ("Training", [
        ("Losses", "short", [("saavn_learner_loss", "{{player}} {{term}}")]),
        ("Approx. KL", "short", [("saavn_learner_approx_kl", "{{player}}")]),
        ("Clip fraction", "percentunit", [("saavn_learner_clip_fraction_ratio", "{{player}}")]),
        ("Entropy per head", "short", [("saavn_learner_entropy_nats", "{{head}}")]),
        ("Update time", "s", q50_95("saavn_learner_update_duration_seconds")),
        ("Training episodes", "percentunit", [
            ("saavn_learner_train_spl_ratio", "SPL"), ("saavn_learner_train_success_ratio", "SR")]),
    ]),
    ("Evaluation", [
        ("Eval SPL per environment", "percentunit", [("saavn_eval_spl_ratio", "{{env}} ({{split}})")]),
        ("Eval success rate per environment", "percentunit", [("saavn_eval_success_ratio", "{{env}} ({{split}})")]),
        ("Eval R_mean per environment", "short", [("saavn_eval_reward_mean", "{{env}} ({{split}})")]),
    ]),
]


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
            "version": 1, "editable": True, "refresh": "10s", "time": {"from": "now-1h", "to": "now"},
            "templating": {"list": []}, "annotations": {"list": []}, "panels": panels}


def render() -> str:
    return json.dumps(dashboard(), indent=2) + "\n"


if __name__ == "__main__":
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_name(f".{OUT.name}.tmp")  # temp + rename: Grafana reloads the file while it runs
    tmp.write_text(render())
    os.replace(tmp, OUT)
    print(f"wrote {OUT}")
