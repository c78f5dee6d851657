"""Fault injection with real processes on loopback: a run survives a learner kill -9 + resume from an older checkpoint.

Before learner epochs, a learner resumed from a checkpoint older than the workers' weights stalled the run for good:
the workers ignored every broadcast at or below their own version and the learner dropped their chunks as newer
than itself. Now weights carry the learner's epoch and workers follow a newer epoch at any version.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proc_lines import Lines
from saavn_common.bus.session import free_port
from system_tools import stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)

pytestmark = [pytest.mark.faults, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
SETS = ["dist.chunks_per_update=2", "ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60", "dist.ckpt_every=3"]


def _popen(cmd: list[str]) -> tuple[subprocess.Popen, Lines]:
    p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         stdin=subprocess.DEVNULL)
    return p, Lines(p)


def _version(line: str) -> int:
    return int(re.search(r" v(\d+) step ", line).group(1))


@pytest.mark.timeout(300)
def test_learner_kill9_and_resume_from_an_older_checkpoint_trains_on(small_tree, tmp_path):  # noqa: F811
    port, run = free_port(), tmp_path / "run"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--run-id", "faults", "--data-root", str(small_tree), "--no-shm"]
    learner_cmd = [PY, "-m", "services.learner", *common, "--out", str(run), "--variant", "avn", "--preset", "tiny",
                   "--steps", "1000000", "--num-envs", "2", "--device", "cpu", "--resume"]
    for s in SETS:
        learner_cmd += ["--set", s]
    procs: list[subprocess.Popen] = []
    try:
        router, rl = _popen([PY, "-m", "saavn_common.bus.router", "--listen", ep, "--no-shm"])
        procs.append(router)
        rl.wait_for("listening on", 30)
        learner, ll = _popen(learner_cmd)
        procs.append(learner)
        workers = []
        for i in range(2):
            w, wl = _popen([PY, "-m", "services.sim_worker", *common, "--id", f"w{i}", "--device", "cpu"])
            procs.append(w)
            workers.append(wl)
        ll.wait_for(" v5 step ", 120)          # checkpoints at v3 (every 3 updates), workers now hold v5
        learner.send_signal(signal.SIGKILL)
        learner.wait(10)
        before = max(_version(x) for x in ll.lines if " step " in x and re.search(r" v\d+ step ", x))
        t_kill = time.monotonic()
        learner2, ll2 = _popen(learner_cmd)
        procs.append(learner2)
        resumed = ll2.wait_for("resumed", 60)
        v0 = int(re.search(r"at version (\d+)", resumed).group(1))
        assert v0 < before, (v0, before)        # really resumed below the workers' weights
        line = ll2.wait_for(f" v{before + 1} step ", 120)
        recovered_s = time.monotonic() - t_kill
        assert _version(line) == before + 1
        for wl in workers:
            wl.wait_for("learner epoch", 30)     # each worker logged that it followed the new learner life
        print(f"learner kill -9 at v{before}, resumed at v{v0}: training past v{before} after {recovered_s:.1f} s")
    finally:
        for p in reversed(procs):
            stop_process(p, 10)


@pytest.mark.timeout(420)
def test_saavn_up_survives_a_worker_and_the_learner_killed_mid_run(small_tree, tmp_path):  # noqa: F811
    """`saavn up` restarts a kill -9'd sim worker and a kill -9'd learner (with --resume) and still finishes at
    --steps with exit 0; cluster.json counts the restarts."""
    import json

    run = tmp_path / "run"
    cmd = [PY, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--workers", "2",
           "--steps", "1600", "--out", str(run), "--data-root", str(small_tree), "--num-envs", "2",
           "--eval-every", "1000", "--no-final-eval", "--device", "cpu"]
    for s in SETS:
        cmd += ["--set", s]
    up, lines = _popen(cmd)
    try:
        def pid_of(name: str) -> int:
            end = time.monotonic() + 60
            while time.monotonic() < end:
                try:
                    info = json.loads((run / "cluster.json").read_text())
                    return next(c["pid"] for c in info["children"] if c["name"] == name)
                except (OSError, ValueError, StopIteration):
                    time.sleep(0.2)
            raise AssertionError("no cluster.json")

        def learner_version() -> int:
            log = (run / "logs" / "learner.log").read_text() if (run / "logs" / "learner.log").exists() else ""
            vs = [int(v) for v in re.findall(r" v(\d+) step ", log)]
            return max(vs) if vs else -1

        def wait_version(v: int, timeout_s: float) -> None:
            end = time.monotonic() + timeout_s
            while learner_version() < v:
                assert up.poll() is None and time.monotonic() < end, "\n".join(lines.lines[-30:])
                time.sleep(0.3)

        wait_version(3, 120)
        os.kill(pid_of("sim_worker-1"), signal.SIGKILL)
        lines.wait_for("sim_worker-1 exited with code -9; restart 1/5", 30)
        wait_version(7, 120)
        os.kill(pid_of("learner"), signal.SIGKILL)
        lines.wait_for("learner exited with code -9; restart 1/5", 30)
        rc = up.wait(timeout=300)
        assert rc == 0, "\n".join(lines.lines[-40:])
        info = json.loads((run / "cluster.json").read_text())
        restarts = {c["name"]: c["restarts"] for c in info["children"]}
        assert restarts["sim_worker-1"] == 1 and restarts["learner"] == 1, restarts
        ckpt = __import__("torch").load(run / "checkpoint.pt", weights_only=False)
        assert ckpt["step"] >= 1600
        assert "resumed" in (run / "logs" / "learner.log").read_text()
        # the recordings hold every update of both learner lives (the killed one's file salvaged, none overwritten)
        from saavn_common.bus.recording import find_recordings, read_messages
        files = find_recordings(run / "recordings")
        versions = {m["version"] for f in files if f.name.startswith("learner-")
                    for _, _, m in read_messages([f], ["/train/metrics"])}
        assert len([f for f in files if f.name.startswith("learner-")]) >= 2
        assert versions >= set(range(1, ckpt["version"] + 1)), sorted(versions)
    finally:
        stop_process(up, 30)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("outage_s", [2, 30])
def test_router_restart_on_the_same_port_training_resumes(small_tree, tmp_path, outage_s):  # noqa: F811
    """kill -9 the router, start it again on its port after an outage: the clients reconnect, a worker whose chunks
    were lost with the router re-queries the weights and sends again, and the learner's version advances."""
    port, run = free_port(), tmp_path / "run"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--run-id", "faults", "--data-root", str(small_tree), "--no-shm"]
    learner_cmd = [PY, "-m", "services.learner", *common, "--out", str(run), "--variant", "avn", "--preset", "tiny",
                   "--steps", "1000000", "--num-envs", "2", "--device", "cpu"]
    for s in SETS:
        learner_cmd += ["--set", s]
    router_cmd = [PY, "-m", "saavn_common.bus.router", "--listen", ep, "--no-shm"]
    procs: list[subprocess.Popen] = []
    try:
        router, rl = _popen(router_cmd)
        procs.append(router)
        rl.wait_for("listening on", 30)
        learner, ll = _popen(learner_cmd)
        procs.append(learner)
        for i in range(2):
            procs.append(_popen([PY, "-m", "services.sim_worker", *common, "--id", f"w{i}", "--device", "cpu"])[0])
        ll.wait_for(" v3 step ", 120)
        router.send_signal(signal.SIGKILL)
        router.wait(10)
        t_kill = time.monotonic()
        time.sleep(outage_s)
        router2, rl2 = _popen(router_cmd)
        procs.append(router2)
        rl2.wait_for("listening on", 30)
        before = max(_version(x) for x in list(ll.lines) if re.search(r" v\d+ step ", x))
        line = ll.wait_for(f" v{before + 2} step ", 120)
        print(f"router down {outage_s} s: learner past v{before} again {time.monotonic() - t_kill:.1f} s after the "
              f"kill ({_version(line)})")
    finally:
        for p in reversed(procs):
            stop_process(p, 10)
