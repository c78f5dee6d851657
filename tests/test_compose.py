"""`docker compose up` for real: deploy/docker-compose.yml runs the cluster in containers built offline.

Only the image names are swapped (tests/compose_stack.py builds them locally: Debian base by debootstrap, the
project image from a host-made wheelhouse, Prometheus from Debian's package); everything else is the file users run.
Steps (issue 12): 1. up with 2 workers, training advances, evaluator results in the runs volume; 2. scale to 4,
the new workers join with the current weights and their chunks are trained on; 5. Prometheus finds every replica
by DNS and every dashboard query has data (checked while 4 workers run); 3. a worker crash: training goes on, the
restart policy brings it back; 4. a learner crash: it restarts with --resume, the version counter continues;
6. at --steps the learner exits 0 and so do the workers and the evaluator (`docker compose up` returns), final
checkpoint and results in the volume; 7. `down -v` leaves no container, volume or network.

Runs with `pytest -m compose` (.ci/run); skips with one line where no Docker engine can run. Stage times are
printed at the end (and written to $SAAVN_COMPOSE_TIMINGS when set).
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

import compose_stack as cs
from test_deploy import dashboard_queries

pytestmark = [pytest.mark.compose, pytest.mark.slow, pytest.mark.timeout(2400)]

RUN_ID = "ctest"
ENVS = 2                 # per worker: one chunk = 2 envs x T 64 = 128 steps, one update = 2 chunks
STEPS_PER_UPDATE = 2 * ENVS * 64
WAIT = float(os.environ.get("SAAVN_COMPOSE_WAIT_S", "420"))   # bound of any one wait (slow, shared machines)

UPDATE = re.compile(r"saavn\.learner: v(\d+) step (\d+)/(\d+)")
CKPT = re.compile(r"checkpoint: version (\d+), step (\d+)")
RESUMED = re.compile(r"resumed \S+ at version (\d+), step (\d+)")
JOINED = re.compile(r"worker (sim-worker-\S+): \d+ envs of .* policy version (\d+)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, pred, timeout_s: float = WAIT, every_s: float = 1.0):
    end = time.monotonic() + timeout_s
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(every_s)


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())




class Stages:
    def __init__(self) -> None:
        self.t: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        self.t[name] = round(seconds, 1)

    def report(self) -> str:
        return "\n".join(f"  {k:<56s} {v:7.1f} s" for k, v in self.t.items())


@pytest.fixture(scope="module")
def docker():
    d = cs.running_daemon("compose test")
    compose = cs.compose_command(d.docker)
    if compose is None:
        d.close()
        pytest.skip("compose test: neither `docker compose` nor docker-compose is installed")
    yield d, compose
    d.close()


def learner_updates(lines: list[str]) -> list[tuple[int, int]]:
    return [(int(m[1]), int(m[2])) for ln in lines if (m := UPDATE.search(ln))]


def test_compose_cluster(docker, tmp_path, capsys):
    d, compose = docker
    st = Stages()
    t0 = time.monotonic()
    base = cs.base_image(d.docker)
    st.add(f"base image ({base})", time.monotonic() - t0)
    t = time.monotonic()
    wheels = cs.wheelhouse()
    deb = cs.prometheus_deb()
    st.add(f"wheelhouse + prometheus .deb ({len(list(wheels.glob('*.whl')))} wheels)", time.monotonic() - t)
    t = time.monotonic()
    cs.build_project_image(d.docker, wheels, tmp_path)
    st.add("build project image (offline)", time.monotonic() - t)
    t = time.monotonic()
    cs.build_prometheus_image(d.docker, deb, tmp_path)
    cs.build_alertmanager_image(d.docker, cs.debian_deb("prometheus-alertmanager"), tmp_path)
    st.add("build prometheus + alertmanager images (offline)", time.monotonic() - t)

    ports = {"router": free_port(), "prometheus": free_port(), "grafana": free_port(), "alertmanager": free_port()}
    env = {"SAAVN_RUN_ID": RUN_ID, "SAAVN_STEPS": "10000000", "SAAVN_ENVS_PER_WORKER": str(ENVS),
           "SAAVN_CKPT_EVERY": "2", "SAAVN_EVAL_EPISODES": "2", "SAAVN_EVAL_EVERY": "1",
           "SAAVN_ROUTER_PUBLISH": f"127.0.0.1:{ports['router']}",
           "SAAVN_PROMETHEUS_PUBLISH": f"127.0.0.1:{ports['prometheus']}",
           "SAAVN_GRAFANA_PUBLISH": f"127.0.0.1:{ports['grafana']}", "SAAVN_GRAFANA_ADMIN_PASSWORD": "compose-test",
           "SAAVN_ALERTMANAGER_PUBLISH": f"127.0.0.1:{ports['alertmanager']}", "SAAVN_WORKERS": "2",
           "SAAVN_ALERT_WEBHOOK_URL": "http://alert_sink:8080/saavn-alerts"}
    p = cs.Project(d.docker, compose, "saavnct", cs.override_file(tmp_path / "images.yml"), env)
    p.compose("down", "-v", "--remove-orphans", timeout=300)   # leftovers of an interrupted run
    # grafana: no image here; `certs` first (the bus is mTLS + ACL, the router and services wait for it)
    services = ["certs", "router", "data", "learner", "sim_worker", "evaluator", "prometheus", "alertmanager",
                "alert_sink"]
    try:
        # ---- 1. up with 2 workers: training advances, the evaluator writes results into the runs volume
        t = time.monotonic()
        p.compose("up", "-d", "--no-build", "--scale", "sim_worker=2", *services, timeout=WAIT)
        st.add("compose up -d (router, data, learner healthy, workers)", time.monotonic() - t)
        [learner] = p.containers("learner")
        assert p.inspect(learner)["Config"]["User"] == "saavn"
        wait_for("the first update", lambda: learner_updates(p.logs(learner)))
        st.add("up -> first update", time.monotonic() - t)
        wait_for("3 updates", lambda: len(learner_updates(p.logs(learner))) >= 3)
        [evaluator] = p.containers("evaluator")
        wait_for("evaluator results in the runs volume", lambda: p.compose(
            "exec", "-T", "evaluator", "test", "-s", f"/runs/{RUN_ID}/eval/results.jsonl", check=False
        ).returncode == 0, every_s=3)
        st.add("up -> evaluator results in the volume", time.monotonic() - t)
        # the published router port answers on loopback: a remote worker would join through it
        from saavn_common.bus.channels import RunBus
        from saavn_common.bus.session import BusConfig, open_session
        # as an operator of this deployment: its CA lives in the certs volume (the suite's own CA is refused)
        mine = tmp_path / "compose-certs"
        mine.mkdir(mode=0o700)
        for name in ("ca.crt", "operator.crt", "operator.key"):
            data = p.compose("exec", "-T", "learner", "cat", f"/certs/{name}").stdout
            (mine / name).write_text(data)
        (mine / "operator.key").chmod(0o600)
        session = open_session(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{ports['router']}"],
                                         role="operator", certs=str(mine)))
        try:
            assert RunBus(session, RUN_ID).fetch_config(10.0) is not None, "no run config through the router port"
        finally:
            session.close()

        # ---- 2. scale to 4 while it runs: the new workers join with the current weights
        first = set(p.containers("sim_worker"))
        v_scale = learner_updates(p.logs(learner))[-1][0]
        t = time.monotonic()
        p.compose("up", "-d", "--no-build", "--no-deps", "--no-recreate", "--scale", "sim_worker=4", "sim_worker",
                  timeout=WAIT)
        new = sorted(set(p.containers("sim_worker")) - first)
        assert len(new) == 2

        def joined(cid: str) -> tuple[str, int] | None:
            m = next((m for ln in p.logs(cid) if (m := JOINED.search(ln))), None)
            return (m[1], int(m[2])) if m else None
        joins = {cid: wait_for("a scaled-up worker to join", lambda c=cid: joined(c)) for cid in new}
        st.add("scale 2 -> 4: both new workers joined", time.monotonic() - t)
        assert all(v >= v_scale for _, v in joins.values()), (v_scale, joins)
        new_ids = {wid for wid, _ in joins.values()}

        # ---- 5. Prometheus (same compose file) finds all 4 replicas by DNS; every dashboard query has data
        prom = f"http://127.0.0.1:{ports['prometheus']}"
        t = time.monotonic()

        def targets_up():
            try:
                tg = get_json(f"{prom}/api/v1/targets")["data"]["activeTargets"]
            except OSError:
                return None
            jobs = {}
            for x in tg:
                jobs.setdefault(x["labels"]["job"], []).append(x["health"])
            ok = all(jobs.get(j) == ["up"] for j in ("router", "learner", "evaluator"))
            return jobs if ok and jobs.get("sim_worker") == ["up"] * 4 else None
        wait_for("Prometheus to scrape router, learner, evaluator and 4 workers", targets_up, every_s=2)
        st.add("Prometheus: 4 worker replicas found by DNS, all up", time.monotonic() - t)
        queries = dashboard_queries(RUN_ID)   # the dashboard's `run` variable set to this run
        runs = get_json(f"{prom}/api/v1/label/run_id/values?match[]=saavn_service_info")["data"]
        assert runs == [RUN_ID], runs   # what the `run` variable offers
        assert len(queries) >= 20

        def missing() -> list[str]:
            out = []
            for title, expr in queries:
                res = get_json(f"{prom}/api/v1/query?" + urllib.parse.urlencode({"query": expr}))
                assert res["status"] == "success", (title, expr, res)
                if not res["data"]["result"]:
                    out.append(f"{title}: {expr}")
            return out
        end = time.monotonic() + WAIT
        while (left := missing()) and time.monotonic() < end:
            time.sleep(3)
        assert not left, "dashboard queries without data:\n" + "\n".join(left)
        st.add("Prometheus: every dashboard query has data", time.monotonic() - t)

        # ---- 3. a worker crashes: training goes on, the restart policy brings it back (one of the first two:
        # the scaled-up ones must still be there at the end, when the learner's recordings show whose chunks counted)
        victim = sorted(first)[0]
        v_before = learner_updates(p.logs(learner))[-1][0]
        n_before = len(p.logs(victim))
        t = time.monotonic()
        p.crash(victim)
        wait_for("the crashed worker to be restarted", lambda: p.restarts(victim) >= 1 and p.state(victim)["Running"])
        st.add("worker crash -> restarted by Docker", time.monotonic() - t)
        wait_for("the restarted worker to rejoin",
                 lambda: any(JOINED.search(ln) for ln in p.logs(victim)[n_before:]))
        st.add("worker crash -> rejoined", time.monotonic() - t)
        wait_for("training to go on", lambda: learner_updates(p.logs(learner))[-1][0] >= v_before + 2)

        # ---- 4. the learner crashes: restarted with --resume, the version counter continues
        n_log = len(p.logs(learner))
        ckpt = wait_for("a fresh checkpoint", lambda: [(int(m[1]), int(m[2])) for ln in p.logs(learner)[n_log:]
                                                         if (m := CKPT.search(ln))])[-1]
        lines = p.logs(learner)
        last_ckpt = [(int(m[1]), int(m[2])) for ln in lines if (m := CKPT.search(ln))][-1]
        v_kill = learner_updates(lines)[-1][0]
        n_log = len(lines)
        t = time.monotonic()
        p.crash(learner)
        resumed = wait_for("the learner to resume", lambda: next(
            ((int(m[1]), int(m[2])) for ln in p.logs(learner)[n_log:] if (m := RESUMED.search(ln))), None))
        st.add("learner crash -> resumed from checkpoint", time.monotonic() - t)
        assert p.restarts(learner) >= 1
        assert resumed[0] >= last_ckpt[0] >= ckpt[0] > 0 and resumed[0] <= v_kill + 2, (resumed, last_ckpt, v_kill)
        after = wait_for("an update after the resume", lambda: learner_updates(p.logs(learner)[n_log:]))
        st.add("learner crash -> first update after resume", time.monotonic() - t)
        assert after[0][0] == resumed[0] + 1, (after[0], resumed)   # the counter goes on from the checkpoint
        wait_for("the version to pass the one before the crash",
                 lambda: learner_updates(p.logs(learner))[-1][0] > v_kill)

        # ---- 4b. the learner is down for longer than SaavnLearnerDown's `for:` (1m): the alert is active at the
        # Alertmanager's API and the webhook receiver got the notification; started again, it resumes and trains on
        am = f"http://127.0.0.1:{ports['alertmanager']}"
        t = time.monotonic()
        p.compose("stop", "learner", timeout=120)   # a manual stop: no restart policy brings it back

        def am_alert() -> list[dict] | None:
            try:
                alerts = get_json(f"{am}/api/v2/alerts?" + urllib.parse.urlencode(
                    {"filter": 'alertname="SaavnLearnerDown"'}))
            except OSError:
                return None
            return [a for a in alerts if a["status"]["state"] == "active"] or None
        fired = wait_for("SaavnLearnerDown active at the Alertmanager", am_alert, every_s=3)
        st.add("learner stopped -> SaavnLearnerDown at the Alertmanager API", time.monotonic() - t)
        assert fired[0]["labels"]["job"] == "learner" and fired[0]["labels"]["severity"] == "critical", fired
        [sink] = p.containers("alert_sink")

        def notified() -> dict | None:
            for ln in p.logs(sink):
                if "ALERT {" in ln:
                    msg = json.loads(ln.split("ALERT ", 1)[1])
                    if msg["status"] == "firing" and any(a["labels"]["alertname"] == "SaavnLearnerDown"
                                                         for a in msg["alerts"]):
                        return msg
            return None
        msg = wait_for("the SaavnLearnerDown notification at the webhook receiver", notified, every_s=2)
        st.add("learner stopped -> notification at the webhook", time.monotonic() - t)
        assert msg["receiver"] == "saavn" and msg["groupLabels"]["alertname"] == "SaavnLearnerDown", msg
        n_log = len(p.logs(learner))
        p.compose("start", "learner", timeout=120)
        wait_for("an update after the learner came back", lambda: learner_updates(p.logs(learner)[n_log:]))

        # ---- 6. the run reaches --steps: learner, workers and evaluator exit 0 and `compose up` returns
        step_now = learner_updates(p.logs(learner))[-1][1]
        target = step_now + 8 * STEPS_PER_UPDATE
        t = time.monotonic()
        # a new step target recreates the learner (it checkpoints on SIGTERM and resumes); the rest is up to date
        up = p.popen("up", "--no-build", "--scale", "sim_worker=4", "learner", "sim_worker", "evaluator",
                     log=tmp_path / "up.log", env={"SAAVN_STEPS": str(target)})
        try:
            rc = up.wait(timeout=WAIT)
        except Exception:
            up.kill()
            raise AssertionError("`docker compose up` did not return:\n" + (tmp_path / "up.log").read_text()[-3000:])
        st.add(f"compose up (--steps {target}) -> returned", time.monotonic() - t)
        assert rc == 0, (tmp_path / "up.log").read_text()[-3000:]
        finals = {s: p.containers(s) for s in ("learner", "sim_worker", "evaluator")}
        assert len(finals["sim_worker"]) == 4 and len(finals["learner"]) == 1
        time.sleep(5)   # a restart policy would have fired by now
        for s, cids in finals.items():
            for cid in cids:
                stt = p.state(cid)
                assert not stt["Running"] and stt["ExitCode"] == 0, (s, cid[:12], stt, p.logs(cid)[-20:])
        summary = json.loads(p.in_volume(f"""
import json, torch
from pathlib import Path
from saavn_common.bus.recording import read_messages
run = Path('/runs/{RUN_ID}')
ck = torch.load(run / 'checkpoint.pt', map_location='cpu', weights_only=False)
rows = [json.loads(l) for l in (run / 'eval/results.jsonl').read_text().splitlines()]
workers = set()
for f in sorted((run / 'recordings').glob('learner-*.mcap')):
    try:
        for topic, _t, msg in read_messages([f]):
            workers.update(msg.get('workers') or [])
    except Exception:
        pass   # the file of the crashed learner ends without its footer
print(json.dumps({{'version': ck['version'], 'step': ck['step'], 'owner': (run / 'checkpoint.pt').owner(),
                  'evaluated': sorted({{r['policy_version'] for r in rows}}), 'workers': sorted(workers)}}))
""").strip().splitlines()[-1])
        assert summary["step"] >= target and summary["version"] > v_kill, summary
        assert summary["owner"] == "saavn"
        assert summary["version"] in summary["evaluated"], summary["evaluated"][-5:]   # the final version too
        # chunks of the scaled-up workers (and of the restarted one: a new id) went into updates
        assert new_ids <= set(summary["workers"]) and len(summary["workers"]) >= 4, (new_ids, summary["workers"])
    finally:
        # ---- 7. down -v leaves nothing behind
        t = time.monotonic()
        p.compose("down", "-v", "--remove-orphans", timeout=300, check=False)
        st.add("compose down -v", time.monotonic() - t)
        st.add("total", time.monotonic() - t0)
        if os.environ.get("SAAVN_COMPOSE_TIMINGS"):
            Path(os.environ["SAAVN_COMPOSE_TIMINGS"]).write_text(json.dumps(st.t, indent=1))
        with capsys.disabled():
            print("\ncompose test stage times:\n" + st.report())
    assert p.resources() == {"container": [], "volume": [], "network": []}
