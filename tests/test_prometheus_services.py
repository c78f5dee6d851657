"""A real Prometheus scrapes a real `saavn up` cluster (router, learner, 2 sim workers, evaluator) on loopback:
every PromQL expression of the committed Grafana dashboard returns finite data once training advanced and an
evaluation happened, and each service's live /metrics exposition passes `promtool check metrics`."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from saavn_common.bus.session import free_port
from system_tools import require_tool, stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)
from test_deploy import DEPLOY, dashboard_queries

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


def _get(url: str, timeout: float = 5.0) -> bytes:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read()


def _query(base: str, expr: str) -> list[dict]:
    res = json.loads(_get(f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": expr})))
    assert res["status"] == "success", (expr, res)
    return res["data"]["result"]


def _finite(result: list[dict]) -> bool:
    """At least one series with a finite value (histogram_quantile over no observations is NaN: not data)."""
    return any(math.isfinite(float(s["value"][1])) for s in result)


def _scrape_config(ports: dict[str, list[int]], path: Path) -> None:
    """The deploy config with the cluster's loopback ports (job names kept: panels filter on job="sim_worker")."""
    cfg = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
    cfg["global"] = {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"}
    for job in cfg["scrape_configs"]:
        job.pop("dns_sd_configs", None)
        job["static_configs"] = [{"targets": [f"127.0.0.1:{p}" for p in ports[job["job_name"]]]}]
    path.write_text(yaml.safe_dump(cfg))


@pytest.mark.timeout(240)
def test_prometheus_scrapes_real_services_and_answers_every_panel(small_tree, tmp_path):  # noqa: F811
    prometheus, promtool = require_tool("prometheus"), require_tool("promtool")
    run = tmp_path / "run"
    # --steps far beyond what the test waits for: the cluster keeps serving until the test stops it
    cmd = [sys.executable, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "saavn:PVC",
           "--workers", "2", "--steps", "1000000", "--out", str(run), "--data-root", str(small_tree),
           "--num-envs", "2", "--eval-every", "2", "--eval-episodes", "1", "--no-final-eval",
           "--set", "ppo.num_steps=16", "--set", "ppo.epochs=2", "--set", "env.max_steps=40",
           "--set", "dist.ckpt_every=1"]   # a checkpoint early: the checkpoint-age panel has data
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    up_out: list[str] = []
    threading.Thread(target=lambda: up_out.extend(up.stdout), daemon=True).start()
    prom = None
    info: dict = {}
    try:
        deadline = time.monotonic() + 180
        while not (run / "cluster.json").is_file():
            assert up.poll() is None and time.monotonic() < deadline, "".join(up_out)
            time.sleep(0.2)
        info = json.loads((run / "cluster.json").read_text())
        ports: dict[str, list[int]] = {}
        for c in info["children"]:
            ports.setdefault(c["name"].split("-")[0], []).append(c["metrics_port"])
        assert {k: len(v) for k, v in ports.items()} == {"router": 1, "learner": 1, "sim_worker": 2, "evaluator": 1}
        _scrape_config(ports, tmp_path / "prometheus.yml")
        web = free_port()
        prom = subprocess.Popen([prometheus, f"--config.file={tmp_path / 'prometheus.yml'}",
                                 f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{web}"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{web}"
        queries = dashboard_queries()
        assert len(queries) >= 20
        missing = [f"{t}: {e}" for t, e in queries]
        t0 = time.monotonic()
        while time.monotonic() < deadline:
            time.sleep(2.0)
            assert up.poll() is None, "".join(up_out)
            try:
                targets = json.loads(_get(f"{base}/api/v1/targets"))["data"]["activeTargets"]
            except OSError:
                assert prom.poll() is None, "prometheus exited"
                continue
            if len(targets) != 5 or not all(t["health"] == "up" for t in targets):
                continue
            # training advanced (>= 2 published versions) and the evaluator finished at least one env
            if not (_finite(_query(base, "saavn_learner_weights_version >= 2"))
                    and _finite(_query(base, "saavn_eval_runs_total > 0"))):
                continue
            missing = [f"{title}: {expr}" for title, expr in queries if not _finite(_query(base, expr))]
            if not missing:
                break
        waited_s = time.monotonic() - t0
        assert not missing, "dashboard queries without data from the real services:\n" + "\n".join(missing) + \
            "\n" + "".join(up_out[-20:])
        # the throughput panel reads real, positive rates from both workers
        assert float(_query(base, "sum(rate(saavn_worker_steps_sampled_total[1m]))")[0]["value"][1]) > 0
        assert len(_query(base, 'saavn_worker_steps_sampled_total{job="sim_worker"} > 0')) == 2
        # every live exposition is valid Prometheus text
        for c in info["children"]:
            text = _get(f"http://127.0.0.1:{c['metrics_port']}/metrics")
            res = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, timeout=30)
            assert res.returncode == 0, (c["name"], res.stdout.decode() + res.stderr.decode())
    finally:
        rc = stop_process(up, 90)  # saavn up stops its children (the learner checkpoints) and exits
        stop_process(prom, 20)
    assert rc == 143, "".join(up_out)  # stopped by SIGTERM, cleanly
    for c in info.get("children", []):
        with pytest.raises(ProcessLookupError):
            os.kill(c["pid"], 0)
    assert (run / "checkpoint.pt").is_file()
    print(f"prometheus: every panel had data {waited_s:.1f} s after Prometheus started")
