"""Fault injection across a real link: a worker in its own network namespace loses its veth link for 30 s, and a
soak where workers join and leave every few seconds. Both assert that training goes on and count what was lost."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netns import NetnsStar, _ip
from proc_lines import Lines
from saavn_common.bus.session import free_port
from system_tools import stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)

pytestmark = [pytest.mark.faults, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
SETS = ["ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60", "dist.ckpt_every=1000"]
VERSION = re.compile(r" v(\d+) step ")


def _versions(lines: Lines) -> list[int]:
    return [int(m.group(1)) for x in list(lines.lines) if (m := VERSION.search(x))]


def _learner(common: list[str], run: Path, chunks_per_update: int) -> list[str]:
    cmd = [PY, "-m", "services.learner", *common, "--out", str(run), "--variant", "avn", "--preset", "tiny",
           "--steps", "10000000", "--num-envs", "2", "--device", "cpu", "--metrics-port", "0"]
    for s in [*SETS, f"dist.chunks_per_update={chunks_per_update}"]:
        cmd += ["--set", s]
    return cmd


def _netns_available() -> bool:
    return os.geteuid() == 0 and shutil.which("ip") is not None


@pytest.mark.timeout(360)
@pytest.mark.skipif(not _netns_available(), reason="needs root and iproute2 (ip netns)")
def test_a_worker_whose_link_is_cut_for_30_s_resumes_and_training_goes_on(small_tree, tmp_path):  # noqa: F811
    port, run = 17461, tmp_path / "run"
    with NetnsStar(1) as net:
        procs: list[subprocess.Popen] = []
        try:
            def start(where: str, cmd: list[str]) -> Lines:
                procs.append(net.popen(where, cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL))
                return Lines(procs[-1])

            router = start("hub", [PY, "-m", "saavn_common.bus.router", "--listen", f"tcp/0.0.0.0:{port}", "--no-shm"])
            router.wait_for("listening on", 30)
            common = ["--run-id", "cut", "--data-root", str(small_tree), "--no-shm"]
            ll = start("hub", _learner(["--connect", f"tcp/127.0.0.1:{port}", *common], run, 1))
            wl = start("leaf1", [PY, "-m", "services.sim_worker", "--connect", f"tcp/{net.hub_addr(1)}:{port}",
                                 *common, "--id", "w-cut", "--wait-timeout", "120"])
            ll.wait_for(" v3 step ", 150)
            _ip("-n", net.names["leaf1"], "link", "set", "veth0", "down")   # the worker's only way to the router
            t_cut, v_cut = time.monotonic(), max(_versions(ll))
            time.sleep(30)
            before = max(_versions(ll))
            assert before <= v_cut + 1, "the learner trained on without its only worker?"  # at most one in flight
            _ip("-n", net.names["leaf1"], "link", "set", "veth0", "up")
            t_up = time.monotonic()
            ll.wait_for(f" v{before + 2} step ", 150)
            recovered = time.monotonic() - t_up
            print(f"veth cut 30 s: learner past v{before} again {recovered:.1f} s after the link came back "
                  f"({time.monotonic() - t_cut:.1f} s after the cut)")
            assert any("no usable chunk" in x or "missing" in x for x in ll.lines), "the learner never said why"
        finally:
            for p in reversed(procs):
                stop_process(p, 15)
            assert wl.lines is not None


def _scrape(port: int) -> dict[str, float]:
    import urllib.request
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = out.get(name, 0.0) + float(value)
    return out


def _total(m: dict[str, float], prefix: str) -> float:
    return sum(v for k, v in m.items() if k.startswith(prefix))


@pytest.mark.timeout(420)
def test_soak_workers_join_and_leave_every_few_seconds(small_tree, tmp_path):  # noqa: F811
    """3 minutes: one worker stays, a second one is started and SIGTERMed/SIGKILLed in turn every ~8 s. Training
    must advance all along; the learner's own counters say how many chunks were accepted, stale, duplicated, lost."""
    port, run = free_port(), tmp_path / "run"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--run-id", "soak", "--data-root", str(small_tree), "--no-shm"]
    procs: list[subprocess.Popen] = []

    def popen(cmd: list[str]) -> tuple[subprocess.Popen, Lines]:
        p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             stdin=subprocess.DEVNULL)
        procs.append(p)
        return p, Lines(p)
    try:
        _, rl = popen([PY, "-m", "saavn_common.bus.router", "--listen", ep, "--no-shm"])
        rl.wait_for("listening on", 30)
        learner, ll = popen(_learner(common, run, 1))
        popen([PY, "-m", "services.sim_worker", *common, "--id", "w-stay", "--device", "cpu"])
        ll.wait_for(" v2 step ", 150)
        metrics_port = int(re.search(r"metrics on http://[\d.]+:(\d+)", "".join(ll.lines)).group(1))
        rss0 = _rss_mb(learner.pid)
        t0, churn, v_start = time.monotonic(), 0, max(_versions(ll))
        marks = []
        while time.monotonic() - t0 < 180:
            w, _ = popen([PY, "-m", "services.sim_worker", *common, "--id", f"w-churn-{churn}", "--device", "cpu"])
            time.sleep(8)
            w.send_signal(signal.SIGKILL if churn % 2 else signal.SIGTERM)  # leave cleanly / crash, in turn
            w.wait(20)
            churn += 1
            marks.append(max(_versions(ll)))
        m = _scrape(metrics_port)
        rss1 = _rss_mb(learner.pid)
        report = {"seconds": round(time.monotonic() - t0), "workers_churned": churn,
                  "versions": marks[-1] - v_start, "steps_received": _total(m, "saavn_learner_steps_received_total"),
                  "chunks_received": _total(m, "saavn_learner_chunks_received_total"),
                  "stale_dropped": _total(m, 'saavn_learner_stale_chunks_total{action="dropped"'),
                  "other_epoch": _total(m, 'saavn_learner_stale_chunks_total{action="other_epoch"'),
                  "duplicate": _total(m, 'saavn_learner_stale_chunks_total{action="duplicate"'),
                  "queue_dropped": _total(m, "saavn_learner_queue_dropped_total"),
                  "rejected": _total(m, "saavn_learner_chunks_rejected_total"),
                  "learner_rss_mb": [round(rss0), round(rss1)]}
        print("soak:", json.dumps(report))
        # training advanced in every third of the soak, nothing was counted twice, and memory did not run away
        thirds = [marks[0], marks[len(marks) // 3], marks[2 * len(marks) // 3], marks[-1]]
        assert all(b > a for a, b in zip(thirds, thirds[1:])), marks
        assert report["duplicate"] == 0 and report["rejected"] == 0
        assert rss1 - rss0 < 200, report
    finally:
        for p in reversed(procs):
            stop_process(p, 15)


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


@pytest.mark.timeout(400)
def test_a_garbage_flood_from_an_authenticated_peer_leaves_training_going(small_tree, tmp_path):  # noqa: F811
    """bench/flood.py as a test: a sim_worker-certificate holder floods the chunk keys; the router's per-session
    limit and the fair chunk queue keep the learner training, the log gets a bounded number of warning lines."""
    sys.path.insert(0, str(ROOT))
    from bench.flood import measure

    r = measure(small_tree, 12.0, tmp_path)
    print("flood:", r)
    assert r["sent"] > 100_000, r                       # it was a flood
    assert r["flooded"] >= 0.6 * r["normal"] > 0, r     # bench/flood.py: 0.87 on a quiet VM; CI shares its cores
    assert r["warning_lines"] <= 10, r                  # one line per reason per minute, not one per message
