"""Sim workers as separate hosts: two real `python -m services.sim_worker` processes, each in its own network
namespace, join a router + learner + evaluator in a hub namespace over their own veth links; the learner trains on
chunks from both, the workers load the broadcast weights, and the chunk bytes provably crossed each link."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netns import NetnsStar
from proc_lines import Lines
from system_tools import stop_process
from saavn_common.bus.recording import find_recordings, read_messages
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
PORT = 7447  # every namespace has its own port space: fixed ports cannot collide with parallel tests
RUN_ID = "nsrun"
SETS = ["dist.chunks_per_update=2", "ppo.num_steps=16", "ppo.epochs=2", "env.max_steps=60"]


def _metric(text: str, name: str) -> float:
    m = re.search(rf"^{name}(?:{{run_id=\"[^\"]*\"}})? (\S+)$", text, re.M)  # every series carries run_id
    assert m, f"{name} not exposed"
    return float(m.group(1))


@pytest.mark.timeout(240)
def test_workers_in_own_namespaces_train_the_learner_over_veth(small_tree, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    with NetnsStar(2) as net:
        procs: dict[str, subprocess.Popen] = {}
        try:
            def start(name: str, where: str, cmd: list[str]) -> Lines:
                procs[name] = net.popen(where, cmd, cwd=ROOT, env=ENV)
                return Lines(procs[name])

            local = f"tcp/127.0.0.1:{PORT}"  # hub services reach the router on the hub's own loopback
            router = start("router", "hub", [PY, "-m", "saavn_common.bus.router", "--listen", f"tcp/0.0.0.0:{PORT}",
                                             "--no-shm"])
            router.wait_for("listening on", 30)
            watch = start("watch", "hub", [PY, "tests/bus_watch.py", local, RUN_ID])
            watch.wait_for("READY", 30)
            common = ["--connect", local, "--run-id", RUN_ID, "--data-root", str(small_tree), "--no-shm"]
            learner_cmd = [PY, "-m", "services.learner", *common, "--out", str(run), "--variant", "saavn:PVC",
                           "--preset", "tiny", "--steps", "192", "--num-envs", "2", "--device", "cpu",
                           "--metrics-port", "9101"]
            for s in SETS:
                learner_cmd += ["--set", s]
            learner = start("learner", "hub", learner_cmd)
            start("evaluator", "hub", [PY, "-m", "services.evaluator", *common, "--out", str(run), "--metrics-port",
                                       "9103", "--every", "2", "--episodes", "1", "--envs", "clean", "--record", "0"])
            # the workers' only way to the router is their own link: --connect the hub's address on it
            for i in (1, 2):
                start(f"w{i}", f"leaf{i}", [PY, "-m", "services.sim_worker", "--connect",
                                            f"tcp/{net.hub_addr(i)}:{PORT}", "--run-id", RUN_ID, "--data-root",
                                            str(small_tree), "--num-envs", "2", "--id", f"w-ns{i}",
                                            "--metrics-port", "9102", "--metrics-addr", "0.0.0.0",  # scraped from the hub
                                            "--no-shm", "--wait-timeout", "120"])
            t0 = time.monotonic()
            # 192 steps / (2 chunks x 2 envs x 16 steps) = 3 updates; the learner then checkpoints and exits 0
            try:
                rc = procs["learner"].wait(150)
            except subprocess.TimeoutExpired:
                raise AssertionError("learner did not finish 192 steps in 150 s:\n" + "\n".join(learner.lines[-40:]))
            train_s = time.monotonic() - t0
            assert rc == 0, "\n".join(learner.lines[-40:])

            # while the workers still run: their metrics, scraped from the hub across each link
            scraped = {}
            for i in (1, 2):
                res = net.run("hub", [PY, "-c", "import urllib.request, sys; sys.stdout.write(urllib.request."
                                      f"urlopen('http://{net.leaf_addr(i)}:9102/metrics', timeout=5).read().decode())"],
                              timeout=30)
                assert res.returncode == 0, res.stderr
                scraped[i] = res.stdout

            # everything else stops cleanly on SIGTERM within the bound
            t_stop = time.monotonic()
            codes = {name: stop_process(procs[name], 30) for name in ("w1", "w2", "evaluator", "watch", "router")}
            stop_s = time.monotonic() - t_stop
            assert codes == dict.fromkeys(codes, 0), codes
            assert stop_s < 40
            assert net.pids() == []  # no process left in any namespace
            links = {i: net.link_bytes(i) for i in (1, 2)}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait(10)

    beats = [ln.split(" ", 5) for ln in watch.lines if ln.startswith("HB ")]
    # both workers' heartbeats reached the hub, carrying broadcast (not only the start-up) weight versions
    wv = {}
    for _, role, wid, _status, version, _c in beats:
        if role == "sim_worker":
            wv[wid] = max(wv.get(wid, -1), int(version))
    assert set(wv) == {"w-ns1", "w-ns2"}, wv
    assert min(wv.values()) >= 1, wv
    # ... and the learner itself counted both as alive (it tracks liveness from those heartbeats)
    learner_beats = [json.loads(c) for _, role, _id, _s, _v, c in beats if role == "learner"]
    assert max(c["workers_alive"] for c in learner_beats) == 2
    final = learner_beats[-1]
    assert final["done"] and final["update"] >= 3 and final["steps"] >= 192
    # the weight version advanced >= 2, trained on chunks from both workers (per-update record of the learner)
    updates = [m for _t, _ns, m in read_messages(find_recordings(run / "recordings"), ["/train/metrics"])]
    assert max(u["version"] for u in updates) >= 2
    used = {w: sum(w in u["workers"] for u in updates) for w in ("w-ns1", "w-ns2")}
    assert min(used.values()) >= 1, used
    # the evaluator (hub) scored the versions it followed
    assert any(ln.startswith("EVAL clean") for ln in watch.lines)
    # every chunk the learner trained on from worker i crossed link i (there is no other path)
    for i in (1, 2):
        chunk_bytes = _metric(scraped[i], "saavn_worker_sent_bytes_total") / _metric(scraped[i],
                                                                                     "saavn_worker_chunks_sent_total")
        assert links[i]["rx"] >= used[f"w-ns{i}"] * chunk_bytes, (i, links[i], chunk_bytes)
        # the start-up weights and at least one broadcast came the other way over the same link
        assert _metric(scraped[i], "saavn_worker_weight_loads_total") >= 2
        assert _metric(scraped[i], "saavn_worker_weights_version") >= 1
    print(f"netns cluster: trained in {train_s:.1f} s, stopped in {stop_s:.1f} s, links {links}, chunks used {used}")
