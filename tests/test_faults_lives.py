"""One worker cannot silence another, with real processes over mTLS + ACL (issue 22): a peer holding the run's
worker certificate sends one chunk under a real worker's id with seq 2**62 (before: every later chunk of that
worker counted 'duplicate', the learner stuck for good), and a worker kill -9'd and restarted with the same --id
(before: all its chunks 'duplicate' until its sequence passed the old one). Both times the learner trains on."""

from __future__ import annotations

import re
import signal
import subprocess
import time
import urllib.request

import pytest

from proc_lines import Lines
from saavn_common.bus.session import free_port
from system_tools import stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)
from test_faults import ENV, PY, ROOT

pytestmark = [pytest.mark.faults, pytest.mark.integration]

SETS = ["dist.chunks_per_update=2", "ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60"]


def _popen(cmd: list[str]) -> tuple[subprocess.Popen, Lines]:
    p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         stdin=subprocess.DEVNULL)
    return p, Lines(p)


def _version(lines: Lines) -> int:
    vs = [int(m.group(1)) for x in list(lines.lines) for m in [re.search(r" v(\d+) step ", x)] if m]
    return max(vs) if vs else -1


def _advances(ll: Lines, by: int, timeout_s: float) -> float:
    """Seconds until the learner's version is ``by`` past where it is now (AssertionError on timeout)."""
    t0, v0 = time.monotonic(), _version(ll)
    ll.wait_for(f" v{v0 + by} step ", timeout_s)
    return time.monotonic() - t0


@pytest.mark.timeout(400)
def test_a_forged_seq_chunk_and_a_same_id_restart_do_not_silence_the_worker(small_tree, tmp_path):  # noqa: F811
    port, mport, run = free_port(), free_port(), tmp_path / "run"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--run-id", "lives", "--data-root", str(small_tree), "--no-shm"]
    learner_cmd = [PY, "-m", "services.learner", *common, "--out", str(run), "--variant", "avn", "--preset", "tiny",
                   "--steps", "1000000", "--num-envs", "2", "--device", "cpu", "--metrics-port", str(mport)]
    for s in SETS:
        learner_cmd += ["--set", s]
    worker_cmd = [PY, "-m", "services.sim_worker", *common, "--id", "w0", "--device", "cpu"]
    other_cmd = [PY, "-m", "services.sim_worker", *common, "--id", "w1", "--device", "cpu"]
    procs: list[subprocess.Popen] = []
    try:
        router, rl = _popen([PY, "-m", "saavn_common.bus.router", "--listen", ep, "--no-shm"])
        procs.append(router)
        rl.wait_for("listening on", 30)
        learner, ll = _popen(learner_cmd)
        procs.append(learner)
        worker, _ = _popen(worker_cmd)
        other, _ = _popen(other_cmd)
        procs += [worker, other]
        ll.wait_for(" v3 step ", 120)
        # the real workers held (SIGSTOP), so the forged chunk arrives at the learner's own version (lag 0) and is
        # not merely dropped as stale: the hostile tester's case under `saavn up --workers 2`
        for p in (worker, other):
            p.send_signal(signal.SIGSTOP)
        for mode in ("own-life", "no-token"):
            forger, fl = _popen([PY, str(ROOT / "tests" / "forger.py"), *common, "--id", "w0", "--device", "cpu",
                                 "--max-chunks", "1", "--forge", mode])
            procs.append(forger)
            assert forger.wait(120) == 0, "\n".join(fl.lines[-20:])
        ll.wait_for("chunk rejected (seq_jump)", 30)
        ll.wait_for("chunk rejected (unknown_life)", 30)
        for p in (worker, other):
            p.send_signal(signal.SIGCONT)
        after_forged = _advances(ll, 5, 90)           # the real w0 trains on
        worker.send_signal(signal.SIGKILL)
        worker.wait(10)
        t_kill = time.monotonic()
        worker2, _ = _popen(worker_cmd)               # the same --id, a new life
        procs.append(worker2)
        after_restart = _advances(ll, 3, 120)
        with urllib.request.urlopen(f"http://127.0.0.1:{mport}/metrics", timeout=5) as r:
            metrics = r.read().decode()
        dup = float(re.search(r'saavn_learner_stale_chunks_total\{action="duplicate"[^}]*\} (\S+)', metrics).group(1))
        assert dup == 0, metrics
        print(f"forged seq 2**62 chunks: learner +5 versions {after_forged:.1f} s later; w0 kill -9 + restart "
              f"with the same --id: +3 versions {time.monotonic() - t_kill:.1f} s after the kill "
              f"({after_restart:.1f} s after the restart)")
    finally:
        for p in reversed(procs):
            stop_process(p, 10)
