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
