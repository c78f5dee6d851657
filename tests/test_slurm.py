"""One saavn run as one Slurm job (issue 23): deploy/slurm/saavn.sbatch on a real single-host Slurm
(deploy/slurm/single-host.sh: munge, slurmctld, slurmd started here as root). Training advances with two worker
steps; one worker step cancelled is started again without ending the job; ``scontrol requeue`` mid-run stops the
job (the learner checkpoints on Slurm's SIGTERM) and the requeued job resumes the same run directory — versions
continue, no step is trained twice — and finishes at its steps with the final table in the job's output."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_cluster_integration import small_tree  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slurm, pytest.mark.integration, pytest.mark.timeout(900)]
STEPS = 6144


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    missing = [b for b in ("munged", "slurmctld", "slurmd", "sbatch") if shutil.which(b) is None]
    if missing:
        pytest.skip(f"Slurm is not installed ({', '.join(missing)} missing; apt-get install slurm-wlm munge)")
    if os.geteuid() != 0:
        pytest.skip("the single-host Slurm daemons need root")
    state = tmp_path_factory.mktemp("slurm")
    out = subprocess.run([str(ROOT / "deploy/slurm/single-host.sh"), "start", str(state)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    env = dict(os.environ, SLURM_CONF=str(state / "slurm.conf"))
    yield env
    subprocess.run([str(ROOT / "deploy/slurm/single-host.sh"), "stop", str(state)], timeout=60)


def _sh(env: dict, *cmd: str) -> str:
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=30, check=True).stdout


def _job_state(env: dict, job: str) -> tuple[str, int]:
    info = _sh(env, "scontrol", "show", "job", job)
    return re.search(r"JobState=(\S+)", info).group(1), int(re.search(r"Restarts=(\d+)", info).group(1))


def _worker_steps(env: dict, job: str) -> list[str]:
    """Step ids of the job's running worker steps (`squeue -s`: JOB.STEP NAME)."""
    rows = _sh(env, "squeue", "-h", "-s", "-j", job, "-o", "%i %j").split("\n")
    return [r.split()[0] for r in rows if r.strip() and "saavn-worker" in r]


def _curve(run: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in (run / "curve.jsonl").read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError):  # not written yet / a line being appended
        return []


def _wait(what: str, cond, timeout_s: float, out: Path) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(1.0)
    text = out.read_text() if out.exists() else "(no job output yet)"
    raise AssertionError(f"timed out waiting for {what}; job output:\n{text[-4000:]}")


def test_a_slurm_job_trains_survives_a_worker_step_cancel_and_resumes_after_requeue(slurm, small_tree, tmp_path):  # noqa: F811
    run, out = tmp_path / "run", tmp_path / "job.out"
    env = dict(slurm, SAAVN_STEPS=str(STEPS), SAAVN_PRESET="tiny", SAAVN_VARIANT="avn", SAAVN_WORKERS="2",
               SAAVN_LISTEN_HOST="127.0.0.1", SAAVN_MAKE_DATA="0", SAAVN_DATA_ROOT=str(small_tree),
               SAAVN_RUN_DIR=str(run), SAAVN_WORKER_ENVS="2", SAAVN_PYTHON=sys.executable, SAAVN_RESTART_DELAY_S="1",
               SAAVN_UP_ARGS="--eval-every 100000 --eval-episodes 2 --set ppo.num_steps=16 --set ppo.epochs=1 "
                             "--set env.max_steps=60 --set dist.ckpt_every=10",
               PYTHONPATH=str(ROOT))
    job = _sh(env, "sbatch", "--parsable", "--ntasks=3", "--chdir", str(ROOT), f"--output={out}",
              str(ROOT / "deploy/slurm/saavn.sbatch")).strip().split(";")[0]
    try:
        # training advances with both worker steps
        _wait("training to advance", lambda: len(_curve(run)) >= 5 and len(_worker_steps(env, job)) == 2, 240, out)

        # a cancelled worker step is started again; the job goes on
        first = _worker_steps(env, job)
        _sh(env, "scancel", first[0])
        _wait("the cancelled worker step to be started again",
              lambda: "restart 1" in out.read_text() and len(set(_worker_steps(env, job)) - set(first)) == 1, 90, out)
        assert _job_state(env, job)[0] == "RUNNING"
        steps_after_cancel = _curve(run)[-1]["step"]
        _wait("chunks from the new worker step", lambda: _curve(run)[-1]["step"] > steps_after_cancel + 256, 120, out)

        # requeue mid-run: Slurm's SIGTERM makes the learner checkpoint; the job starts again and resumes
        assert _curve(run)[-1]["step"] < STEPS
        _sh(env, "scontrol", "requeue", job)
        # Slurm holds a requeued job for 2 minutes (Reason=BeginTime); once it is pending, release it now, as an
        # administrator would, so the test does not wait them out
        _wait("the requeued job to be pending", lambda: _job_state(env, job)[0] == "PENDING", 120, out)
        _sh(env, "scontrol", "update", f"JobId={job}", "StartTime=now")
        _wait("the requeued job to start again", lambda: "start 1 on" in out.read_text(), 240, out)
        _wait("the job to finish", lambda: _job_state(env, job)[0] in ("COMPLETED", "FAILED", "CANCELLED"), 420, out)
    finally:
        subprocess.run(["scancel", job], env=env, timeout=30)
    text = out.read_text()
    state, restarts = _job_state(env, job)
    assert (state, restarts) == ("COMPLETED", 1), text[-3000:]
    assert "final evaluation on test_telephone" in text and "| avn @ v" in text, text[-3000:]

    learner_log = (run / "logs" / "learner.log").read_text()
    resumed = re.findall(r"resumed \S+ at version (\d+), step (\d+)", learner_log)
    assert len(resumed) == 1, learner_log[-3000:]
    rows = _curve(run)
    steps, versions = [r["step"] for r in rows], [r["version"] for r in rows]
    # no step trained twice, versions continue across the requeue, the run ends at its steps
    assert steps == sorted(set(steps)) and versions == sorted(set(versions)), (steps, versions)
    assert int(resumed[0][0]) in versions and int(resumed[0][1]) in steps
    assert steps[-1] >= STEPS
