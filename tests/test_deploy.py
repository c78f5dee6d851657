"""deploy/: compose files and Prometheus config validate; a real Prometheus scraping the services' telemetry
answers every Grafana dashboard query with data."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from saavn_common.bus.session import free_port
from saavn_common.telemetry import SERVICE_METRICS, metric_names

from system_tools import require_tool

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
sys.path.insert(0, str(DEPLOY / "grafana"))
import make_dashboard  # noqa: E402


def dashboard_queries(run_id: str = ".+", cuda: bool = False) -> list[tuple[str, str]]:
    """Every panel query of the committed dashboard with its variables filled in as Grafana fills them for the run
    ``run_id`` (a regex: ``.+`` = the one run there is); the GPU row only with ``cuda`` (no data on a CPU)."""
    board = json.loads((DEPLOY / "grafana/dashboards/saavn.json").read_text())
    assert [v["name"] for v in board["templating"]["list"]] == ["run"]
    out, row = [], ""
    for p in board["panels"]:
        if p["type"] == "row":
            row = p["title"]
        elif cuda or row not in make_dashboard.CUDA_ONLY_ROWS:
            out += [(p["title"], t["expr"].replace("$run", run_id).replace("$__rate_interval", "1m"))
                    for t in p["targets"]]
    return out


COMPOSE_ENV = dict(os.environ, SAAVN_GRAFANA_ADMIN_PASSWORD="test-password")


def test_compose_config_validates():
    tool = require_tool("docker-compose")
    for files in (["docker-compose.yml"], ["docker-compose.yml", "docker-compose.gpu.yml"]):
        args = [a for f in files for a in ("-f", f)]
        res = subprocess.run([tool, *args, "config"], cwd=DEPLOY, capture_output=True, text=True, timeout=60,
                             env=COMPOSE_ENV)
        assert res.returncode == 0, res.stderr
        cfg = yaml.safe_load(res.stdout)
        services = cfg["services"]
        assert {"router", "learner", "sim_worker", "evaluator", "prometheus", "grafana"} <= set(services)
        worker = services["sim_worker"]
        # scalable with --scale: no fixed name, no host port
        assert "container_name" not in worker and "ports" not in worker
        assert "--connect=tcp/router:7447" in worker["command"]
        # the learner exits 0 at --steps: restarting it then would loop (resume, done, exit, restart ...)
        assert {n: services[n]["restart"] for n in ("learner", "sim_worker", "evaluator")} == \
            dict.fromkeys(("learner", "sim_worker", "evaluator"), "on-failure")
        assert services["router"]["restart"] == "unless-stopped"
        assert any(str(p.get("published", p) if isinstance(p, dict) else p).startswith("7447")
                   for p in services["router"]["ports"])
        # secure by default: every bus service presents its role's certificate from the certs volume, made by
        # the one-shot certs service before any of them starts
        for name in ("router", "learner", "sim_worker", "evaluator"):
            assert services[name]["environment"]["SAAVN_CERTS"] == "/certs", name
            assert "SAAVN_INSECURE" not in services[name]["environment"], name
        # (workers and the evaluator wait for a healthy learner, which waits for the certs)
        for name in ("router", "learner"):
            assert services[name]["depends_on"]["certs"]["condition"] == "service_completed_successfully", name
        assert "saavn certs --out /certs" in " ".join(services["certs"]["command"])
        grafana = services["grafana"]["environment"]
        assert grafana["GF_AUTH_ANONYMOUS_ENABLED"] == "false"
        assert grafana["GF_SECURITY_ADMIN_PASSWORD"] == "test-password"
    assert services["learner"]["build"]["dockerfile"] == "deploy/Dockerfile.cuda"
    # the override replaces the learner's command whole: it must keep every flag of the base file's (a GPU learner
    # without --metrics-addr=0.0.0.0 was unreachable for Prometheus: every learner panel and alert went silent)
    res = subprocess.run([tool, "-f", "docker-compose.yml", "config"], cwd=DEPLOY, capture_output=True, text=True,
                         timeout=60, env=COMPOSE_ENV)
    base = yaml.safe_load(res.stdout)["services"]["learner"]["command"]
    assert set(base) <= set(services["learner"]["command"]), set(base) - set(services["learner"]["command"])
    assert "--device=cuda" in services["learner"]["command"]
    assert "--device=cuda" in services["learner"]["command"]


def test_compose_security_opt_outs_are_explicit():
    tool = require_tool("docker-compose")
    # no Grafana admin password: compose refuses with one message naming the variable
    env = {k: v for k, v in COMPOSE_ENV.items() if k != "SAAVN_GRAFANA_ADMIN_PASSWORD"}
    res = subprocess.run([tool, "-f", "docker-compose.yml", "config", "-q"], cwd=DEPLOY, capture_output=True,
                         text=True, timeout=60, env=env)
    assert res.returncode != 0 and "SAAVN_GRAFANA_ADMIN_PASSWORD" in res.stderr, res.stderr
    # the documented insecure override: plain TCP for every bus service, nothing else changed
    res = subprocess.run([tool, "-f", "docker-compose.yml", "-f", "docker-compose.insecure.yml", "config"],
                         cwd=DEPLOY, capture_output=True, text=True, timeout=60, env=COMPOSE_ENV)
    assert res.returncode == 0, res.stderr
    services = yaml.safe_load(res.stdout)["services"]
    for name in ("router", "learner", "sim_worker", "evaluator"):
        envs = services[name]["environment"]
        assert envs["SAAVN_INSECURE"] == "1" and envs["SAAVN_CERTS"] == "", name
        assert envs["SAAVN_RUN_ID"] == "compose", name  # merged, not replaced


def test_prometheus_config_and_dashboard_are_consistent():
    promtool = require_tool("promtool")
    res = subprocess.run([promtool, "check", "config", str(DEPLOY / "prometheus/prometheus.yml")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    cfg = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    assert set(jobs) == {"router", "learner", "sim_worker", "evaluator"}
    assert jobs["sim_worker"]["dns_sd_configs"][0]["port"] == 9102
    # the committed JSON is what the generator writes
    assert (DEPLOY / "grafana/dashboards/saavn.json").read_text() == make_dashboard.render()
    known = set().union(*(metric_names(cls) for cls in SERVICE_METRICS.values()))
    for title, expr in dashboard_queries():
        for name in re.findall(r"\bsaavn_[a-z_]+", expr):
            base = re.sub(r"_(bucket|count|sum)$", "", name)
            assert name in known or base in known, f"panel {title!r} queries unknown metric {name}"


def _get(url: str, timeout: float = 5.0) -> dict:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_real_prometheus_answers_every_dashboard_panel(tmp_path):
    prometheus = require_tool("prometheus")
    ports_file = tmp_path / "ports.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    feed = subprocess.Popen([sys.executable, str(ROOT / "tests/telemetry_feed.py"), str(ports_file), "70"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    prom = None
    try:
        end = time.monotonic() + 20
        while not ports_file.exists():
            assert feed.poll() is None and time.monotonic() < end, feed.stdout.read() if feed.poll() is not None else "no ports"
            time.sleep(0.1)
        ports = json.loads(ports_file.read_text())
        # the deploy config with loopback targets (job names kept: panels filter on job="sim_worker")
        cfg = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
        cfg["global"] = {"scrape_interval": "1s", "evaluation_interval": "1s"}
        for job in cfg["scrape_configs"]:
            job.pop("dns_sd_configs", None)
            job["static_configs"] = [{"targets": [f"127.0.0.1:{ports[job['job_name']]}"]}]
        (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(cfg))
        web = free_port()
        prom = subprocess.Popen([prometheus, f"--config.file={tmp_path / 'prometheus.yml'}",
                                 f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{web}"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        base = f"http://127.0.0.1:{web}"
        queries = dashboard_queries()
        assert len(queries) >= 20
        missing: list[str] = queries
        end = time.monotonic() + 45
        while time.monotonic() < end:
            time.sleep(1.0)
            try:
                targets = _get(f"{base}/api/v1/targets")["data"]["activeTargets"]
            except OSError:
                assert prom.poll() is None, prom.stdout.read()
                continue
            if not all(t["health"] == "up" for t in targets):
                continue
            missing = []
            for title, expr in queries:
                res = _get(f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": expr}))
                assert res["status"] == "success", (title, expr, res)
                if not res["data"]["result"]:
                    missing.append(f"{title}: {expr}")
            if not missing:
                break
        assert not missing, "dashboard queries without data:\n" + "\n".join(missing)
        assert len(targets) == 4
        # the throughput panel reads real rates
        steps = _get(f"{base}/api/v1/query?" + urllib.parse.urlencode(
            {"query": "sum(rate(saavn_worker_steps_sampled_total[1m]))"}))["data"]["result"]
        assert float(steps[0]["value"][1]) > 0
    finally:
        for p in (prom, feed):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_compose_real_data_override_mounts_the_tree_read_only_and_checks_it():
    tool = require_tool("docker-compose")
    files = ["-f", "docker-compose.yml", "-f", "docker-compose.data.yml"]
    res = subprocess.run([tool, *files, "config"], cwd=DEPLOY, capture_output=True, text=True, timeout=60,
                         env=dict(COMPOSE_ENV, SAAVN_DATA_DIR="/srv/soundspaces", SAAVN_PRESET="paper",
                                  SAAVN_MISSING_RIRS="error"))
    assert res.returncode == 0, res.stderr
    services = yaml.safe_load(res.stdout)["services"]
    for name in ("learner", "sim_worker", "evaluator", "data"):
        # docker-compose v1 writes "SRC:DST:ro", v2 a mapping
        mounts = [v if isinstance(v, str) else f"{v['source']}:{v['target']}{':ro' if v.get('read_only') else ''}"
                  for v in services[name]["volumes"]]
        assert "/srv/soundspaces:/data/paper:ro" in mounts, (name, mounts)
    assert "saavn data check --data-root /data/paper" in " ".join(services["data"]["command"])
    assert "--set=missing_rirs=error" in services["learner"]["command"]   # a missing RIR stops the run
    res = subprocess.run([tool, *files, "config", "-q"], cwd=DEPLOY, capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in COMPOSE_ENV.items() if k != "SAAVN_DATA_DIR"})
    assert res.returncode != 0 and "SAAVN_DATA_DIR" in res.stderr, res.stderr


def test_swarm_stack_is_the_compose_cluster_without_what_swarm_ignores():
    """deploy/docker-stack.yml (run for real by tests/test_swarm.py): what `docker stack deploy` ignores or refuses
    is absent, every bus service presents the CA and its own role's certificate from Swarm secrets, and the
    learner, workers and evaluator run the compose file's commands (no flag lost between the two files)."""
    stack = yaml.safe_load((DEPLOY / "docker-stack.yml").read_text())
    compose = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())["services"]
    services = stack["services"]
    for name, svc in services.items():
        assert "build" not in svc and "depends_on" not in svc, name
        assert svc["deploy"]["endpoint_mode"] == "dnsrr", name   # no virtual IP: works without IPVS
    for role in ("router", "learner", "sim_worker", "evaluator"):
        secrets = {s["target"]: s for s in services[role]["secrets"]}
        assert set(secrets) == {"ca.crt", f"{role}.crt", f"{role}.key"}, role
        assert secrets[f"{role}.key"]["mode"] == 0o400, role
        assert services[role]["environment"]["SAAVN_CERTS"] == "/run/secrets", role
        if role != "router":  # the same flags (their defaults may differ: run id `swarm`, 2 expected workers)
            def flags(cmd: list[str]) -> set[str]:
                return {(a.split("=", 1)[0] + ("=" + a.split("=", 1)[1].split("=")[0] if a.startswith("--set=")
                                                else "")) for a in cmd if a.startswith("--")}
            assert flags(compose[role]["command"]) <= flags(services[role]["command"]), \
                (role, flags(compose[role]["command"]) - flags(services[role]["command"]))
    assert services["sim_worker"]["deploy"]["replicas"] == "${SAAVN_WORKERS:-2}"
    assert services["learner"]["deploy"]["restart_policy"]["condition"] == "on-failure"   # exit 0 at --steps stays
    prom = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
    workers = next(j for j in prom["scrape_configs"] if j["job_name"] == "sim_worker")
    assert "tasks.sim_worker" in workers["dns_sd_configs"][0]["names"]
    data = yaml.safe_load((DEPLOY / "docker-stack.data.yml").read_text())["services"]
    for name in ("learner", "sim_worker", "evaluator"):
        assert data[name]["volumes"][0]["read_only"] and data[name]["environment"]["SAAVN_DATA_EXTERNAL"] == "1"
