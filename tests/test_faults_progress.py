"""Nothing lost, the final evaluation always ends — `saavn up` with real processes (issue 22).

* the learner is kill -9'd after its first *timer* checkpoint but before its first ``dist.ckpt_every``-th update
  (before: "no checkpoint ... starting a new run", back to step 0): it resumes past step 0, from a checkpoint at
  most ``dist.ckpt_every_s`` (+ one update) older than the kill;
* the evaluator is kill -9'd mid-run and again during the final evaluation (before: `saavn up` hung at "final
  evaluation..." for good): `saavn up` exits 0 and prints the final table.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from datetime import datetime
from pathlib import Path

import pytest

from proc_lines import Lines
from system_tools import stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)
from test_faults import ENV, PY, ROOT

pytestmark = [pytest.mark.faults, pytest.mark.integration]

SETS = ["ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60"]
CKPT_EVERY_S = 5.0


def up(run: Path, tree: Path, steps: int, *extra: str) -> tuple[subprocess.Popen, Lines]:
    cmd = [PY, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--workers", "2",
           "--steps", str(steps), "--out", str(run), "--data-root", str(tree), "--num-envs", "2", "--device", "cpu",
           *extra]
    for s in SETS:
        cmd += ["--set", s]
    p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         stdin=subprocess.DEVNULL)
    return p, Lines(p)


def pid_of(run: Path, name: str, not_pid: int | None = None, timeout_s: float = 60) -> int:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            info = json.loads((run / "cluster.json").read_text())
            pid = next(c["pid"] for c in info["children"] if c["name"] == name)
            if pid and pid != not_pid:
                return pid
        except (OSError, ValueError, StopIteration):
            pass
        time.sleep(0.2)
    raise AssertionError(f"no (new) pid of {name} in cluster.json")


def log_text(run: Path, name: str) -> str:
    p = run / "logs" / f"{name}.log"
    return p.read_text(errors="replace") if p.exists() else ""


def wait_log(run: Path, name: str, pattern: str, up_proc: subprocess.Popen, timeout_s: float, count: int = 1) -> str:
    end = time.monotonic() + timeout_s
    while True:
        hits = re.findall(pattern, log_text(run, name))
        if len(hits) >= count:
            return hits[-1]
        assert up_proc.poll() is None and time.monotonic() < end, f"{pattern!r} x{count} not in {name}.log"
        time.sleep(0.3)


def stamp(line: str) -> float:
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


@pytest.mark.timeout(420)
def test_learner_kill9_before_its_first_periodic_checkpoint_resumes_past_step_0(small_tree, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    proc, lines = up(run, small_tree, 3200, "--eval-every", "1000", "--no-final-eval",
                     "--set", "dist.ckpt_every=1000", "--set", f"dist.ckpt_every_s={CKPT_EVERY_S}")
    try:
        wait_log(run, "learner", r"checkpoint: version \d+, step \d+", proc, 180)  # the timer's, not ckpt_every's
        v = int(re.findall(r" v(\d+) step ", log_text(run, "learner"))[-1])
        wait_log(run, "learner", rf" v{v + 2} step ", proc, 60)
        pid = pid_of(run, "learner")
        os.kill(pid, signal.SIGKILL)
        t_kill = time.time()
        lines.wait_for("learner exited with code -9; restart 1/5", 30)
        resumed = wait_log(run, "learner", r"resumed .* at version \d+, step \d+", proc, 120)
        step = int(re.search(r"step (\d+)", resumed).group(1))
        assert step > 0, resumed
        first_life = log_text(run, "learner").split("resumed ")[0].splitlines()
        ckpt = [x for x in first_life if f"step {step}" in x and "checkpoint: version" in x][-1]
        last = [x for x in first_life if re.search(r" v\d+ step \d+/", x)][-1]
        lost = int(re.search(r" step (\d+)/", last).group(1)) - step
        age = t_kill - stamp(ckpt)
        assert age <= CKPT_EVERY_S + 10, (age, ckpt)   # the timer's bound + one update (+ scheduling on 2 cores)
        rc = proc.wait(timeout=300)
        assert rc == 0, "\n".join(lines.lines[-30:])
        print(f"learner kill -9 before its first ckpt_every checkpoint: resumed at step {step}, {lost} env steps "
              f"lost, checkpoint {age:.1f} s older than the kill")
    finally:
        stop_process(proc, 30)


@pytest.mark.timeout(600)
def test_evaluator_kill9_mid_run_and_during_the_final_evaluation_up_exits_0_with_the_table(small_tree,  # noqa: F811
                                                                                           tmp_path):
    run = tmp_path / "run"
    proc, lines = up(run, small_tree, 1600, "--eval-every", "3", "--eval-episodes", "2")
    try:
        wait_log(run, "evaluator", r"evaluating v\d+ \(scheduled", proc, 240)
        first = pid_of(run, "evaluator")
        os.kill(first, signal.SIGKILL)
        lines.wait_for("evaluator exited with code -9; restart 1/5", 30)
        lines.wait_for("final evaluation on", 400)
        t_final = time.monotonic()
        second = pid_of(run, "evaluator", not_pid=first)
        wait_log(run, "evaluator", r"evaluating v\d+ \(requested", proc, 240)
        os.kill(pid_of(run, "evaluator", not_pid=first), signal.SIGKILL)
        t_kill = time.monotonic()
        lines.wait_for("evaluator exited with code -9; restart 2/5", 30)
        rc = proc.wait(timeout=400)
        out = "\n".join(lines.lines)
        assert rc == 0, out[-3000:]
        assert "the trained agent against the random baseline" in out and "| avn @ v" in out, out[-3000:]
        assert (run / "eval" / "table.md").is_file()
        print(f"evaluator kill -9 mid-run (pid {first}) and during the final evaluation (pid {second}): up exited 0 "
              f"{time.monotonic() - t_kill:.0f} s after the second kill ({time.monotonic() - t_final:.0f} s after "
              f"the final evaluation was asked)")
    finally:
        stop_process(proc, 30)
