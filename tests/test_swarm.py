"""`docker stack deploy` for real: deploy/docker-stack.yml on a one-node Docker Swarm (issue 23).

The images are the compose test's, built offline (tests/compose_stack.py); everything else is the stack file users
deploy: certificates as Swarm secrets from `saavn certs`, configs from deploy/. Steps: 1. `docker swarm init`,
`docker stack deploy` with 2 workers, training advances; 2. `docker service scale` to 4, the new workers join with
the current weights; 3. Prometheus (Debian's package image) finds every worker task by `tasks.sim_worker` DNS;
4. one worker task killed: Swarm replaces it and training goes on; 5. the new workers' chunks went into updates
(the learner's recordings); 6. `docker stack rm` leaves nothing running, then `docker swarm leave --force`.

Runs with `pytest -m swarm` (.ci/run, beside the compose test); skips with one line where no Docker engine can run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

import compose_stack as cs
from test_compose import JOINED, free_port, learner_updates, wait_for

pytestmark = [pytest.mark.swarm, pytest.mark.slow, pytest.mark.timeout(1800)]

STACK = "saavnst"
RUN_ID = "stest"
ROOT = Path(__file__).resolve().parents[1]


class Swarm:
    """The stack's services and their task containers on this (only) node."""

    def __init__(self, docker: str, env: dict[str, str]) -> None:
        self.docker, self.env = docker, {**os.environ, **env}

    def run(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        return cs.run([self.docker, *args], timeout=timeout, check=check, env=self.env)

    def containers(self, service: str, running: bool = True) -> list[str]:
        args = ["ps", "-q", "--no-trunc", "--filter", f"label=com.docker.swarm.service.name={STACK}_{service}"]
        return sorted(self.run(*(args if running else [args[0], "-a", *args[1:]])).stdout.split())

    def logs(self, cid: str) -> list[str]:
        res = subprocess.run([self.docker, "logs", cid], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, timeout=60, errors="replace")
        return res.stdout.splitlines()

    def learner_updates(self) -> list[tuple[int, int]]:
        return [u for cid in self.containers("learner") for u in learner_updates(self.logs(cid))]

    def joined(self, cid: str) -> tuple[str, int] | None:
        m = next((m for ln in self.logs(cid) if (m := JOINED.search(ln))), None)
        return (m[1], int(m[2])) if m else None

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.stack.namespace={STACK}"
        return {kind: self.run(kind, "ls", "-q", "--filter", label).stdout.split()
                for kind in ("service", "network", "secret", "config")} | {
            "container": self.run("ps", "-aq", "--filter", label).stdout.split()}

    def remove(self) -> dict[str, list[str]]:
        """`docker stack rm`, then what is left once its tasks are gone (polled up to 3 min); the stack's volumes
        (which Swarm keeps) removed too, so the next deploy starts a new run."""
        self.run("stack", "rm", STACK, timeout=300, check=False)
        end = time.monotonic() + 180
        while any((left := self.leftovers()).values()) and time.monotonic() < end:
            time.sleep(2)  # tasks stop, then the network goes
        for vol in self.run("volume", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={STACK}",
                            check=False).stdout.split():
            self.run("volume", "rm", "-f", vol, check=False, timeout=120)
        return left


def swarm_state(docker: str) -> str:
    return subprocess.run([docker, "info", "--format", "{{.Swarm.LocalNodeState}}"], capture_output=True,
                          text=True, timeout=30).stdout.strip()


@pytest.fixture(scope="module")
def swarm_engine():
    d = cs.running_daemon("swarm test")
    ours = swarm_state(d.docker) != "active"
    if ours:
        res = subprocess.run([d.docker, "swarm", "init", "--advertise-addr", "127.0.0.1"], capture_output=True,
                             text=True, timeout=120)
        if res.returncode != 0:
            d.close()
            pytest.skip(f"swarm test: docker swarm init failed: {res.stderr.strip()[:200]}")
    yield d
    if ours:  # leave the engine as we found it
        subprocess.run([d.docker, "swarm", "leave", "--force"], capture_output=True, timeout=120)
        assert swarm_state(d.docker) == "inactive"
    d.close()


def test_swarm_stack_trains_scales_replaces_a_killed_worker_and_is_found_by_prometheus(swarm_engine, tmp_path):
    d = swarm_engine
    cs.base_image(d.docker)
    cs.build_project_image(d.docker, cs.wheelhouse(), tmp_path)
    cs.build_prometheus_image(d.docker, cs.prometheus_deb(), tmp_path)
    cs.build_alertmanager_image(d.docker, cs.debian_deb("prometheus-alertmanager"), tmp_path)
    certs = tmp_path / "certs"
    subprocess.run([sys.executable, "-m", "services.app.cli", "certs", "--out", str(certs), "--hosts", "router"],
                   cwd=ROOT, check=True, capture_output=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    prom_port = free_port()
    env = {"SAAVN_IMAGE": cs.IMAGE, "SAAVN_PROMETHEUS_IMAGE": cs.PROM_IMAGE, "SAAVN_ALERTMANAGER_IMAGE": cs.AM_IMAGE,
           "SAAVN_GRAFANA_REPLICAS": "0", "SAAVN_GRAFANA_ADMIN_PASSWORD": "swarm-test",
           "SAAVN_CERTS_DIR": str(certs), "SAAVN_RUN_ID": RUN_ID, "SAAVN_STEPS": "10000000",
           "SAAVN_ENVS_PER_WORKER": "2", "SAAVN_WORKERS": "2", "SAAVN_CKPT_EVERY": "2", "SAAVN_EVAL_EPISODES": "2",
           "SAAVN_MAX_POLICY_LAG": "3",  # 4 workers, 2 chunks per update, 2 shared cores: late chunks still count
           "SAAVN_ROUTER_PUBLISH": str(free_port()), "SAAVN_PROMETHEUS_PUBLISH": str(prom_port),
           "SAAVN_ALERTMANAGER_PUBLISH": str(free_port()), "SAAVN_GRAFANA_PUBLISH": str(free_port())}
    sw = Swarm(d.docker, env)
    sw.remove()  # an interrupted earlier run's stack and volumes
    try:
        # ---- 1. deploy with 2 workers: training advances
        sw.run("stack", "deploy", "--resolve-image", "never", "-c", str(cs.DEPLOY / "docker-stack.yml"), STACK,
               timeout=300)
        wait_for("3 learner updates", lambda: len(sw.learner_updates()) >= 3)
        first = wait_for("2 running worker tasks", lambda: (c := sw.containers("sim_worker")) and len(c) == 2 and c)

        # ---- 2. scale 2 -> 4: the new workers join with the current weights
        v_scale = sw.learner_updates()[-1][0]
        sw.run("service", "scale", "--detach", f"{STACK}_sim_worker=4")
        four = wait_for("4 running worker tasks", lambda: (c := sw.containers("sim_worker")) and len(c) == 4 and c)
        new = sorted(set(four) - set(first))
        joins = {c: wait_for("a scaled-up worker to join", lambda c=c: sw.joined(c)) for c in new}
        assert all(v >= v_scale for _, v in joins.values()), (v_scale, joins)

        # ---- 3. Prometheus finds every worker task by DNS (tasks.sim_worker), each once
        def worker_targets() -> list[dict] | None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{prom_port}/api/v1/targets", timeout=10) as r:
                    tg = json.loads(r.read())["data"]["activeTargets"]
            except OSError:
                return None
            w = [t for t in tg if t["labels"]["job"] == "sim_worker"]
            core = {t["labels"]["job"]: t["health"] for t in tg if t["labels"]["job"] in ("router", "learner", "evaluator")}
            return w if len(w) == 4 and all(t["health"] == "up" for t in w) and set(core.values()) == {"up"} else None
        targets = wait_for("Prometheus to scrape 4 worker tasks, router, learner and evaluator", worker_targets)
        assert len({t["labels"]["instance"] for t in targets}) == 4

        # ---- 4. a worker task killed (SIGKILL, as an OOM kill): Swarm starts a replacement; training goes on
        victim = first[0]
        os.kill(int(json.loads(sw.run("inspect", victim).stdout)[0]["State"]["Pid"]), 9)
        replaced = wait_for("a replacement worker task", lambda: (c := sw.containers("sim_worker")) and len(c) == 4
                            and victim not in c and c)
        [repl] = sorted(set(replaced) - set(four))
        wait_for("the replacement to join", lambda: sw.joined(repl))
        v_kill = sw.learner_updates()[-1][0]
        # (long enough that every one of the 4 workers' chunks has been taken into an update)
        wait_for("training to go on", lambda: sw.learner_updates()[-1][0] >= v_kill + 10)

        # ---- 5. the scaled-up and replacement workers' chunks went into updates: the learner's recordings, read
        # once it has stopped (scaled to 0: SIGTERM, checkpoint, recording closed with its index)
        want = {sw.joined(c)[0] for c in (*new, repl)}
        [learner] = sw.containers("learner")
        learner_log = sw.logs(learner)
        (tmp_path / "learner.log").write_text("\n".join(learner_log))
        sw.run("service", "scale", "--detach", f"{STACK}_learner=0")
        wait_for("the learner to stop", lambda: not sw.containers("learner"))

        def trained_on() -> set[str]:
            out = sw.run("run", "--rm", "--network", "none", "-v", f"{STACK}_runs:/runs", "--entrypoint", "python",
                         cs.IMAGE, "-c", RECORDED_WORKERS.format(run=RUN_ID)).stdout.strip().splitlines()
            return set(json.loads(out[-1])) if out else set()
        got = trained_on()
        assert want <= got and len(got) >= 4, (want, got, tmp_path / "learner.log")
    finally:
        # ---- 6. stack rm leaves nothing running
        left = sw.remove()
    assert not any(left.values()), left


# the worker ids whose chunks the learner's updates used (its mcap recordings; a killed life's file may lack its
# footer)
RECORDED_WORKERS = """
import json
from pathlib import Path
from saavn_common.bus.recording import read_messages
workers = set()
for f in sorted(Path('/runs/{run}/recordings').glob('learner-*.mcap')):  # (evaluators' are in dated folders)
    try:
        for topic, _t, msg in read_messages([f]):
            workers.update(msg.get('workers') or [])
    except Exception:
        pass
print(json.dumps(sorted(workers)))
"""
