"""`saavn up` end to end on loopback: router + learner + 2 sim workers + evaluator as real processes train a few
updates on a small generated tree; weight versions advance, the workers' heartbeats report the new versions, the
evaluator publishes results, every metrics endpoint answers, and no child outlives the cluster."""

import fcntl
import json
import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.session import BusConfig, open_session
from saavn_common.errors import UserError

pytestmark = pytest.mark.integration  # ~50-90 s on 2 shared cores; runs in `make test` (CI)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def small_tree(tmp_path_factory) -> Path:
    """One tiny scene with lazy RIRs (~5 s), generated once per test session and shared by xdist workers."""
    from saavn_common.data.generate.make import make_dataset
    from saavn_common.data.generate.presets import get_preset

    base = tmp_path_factory.getbasetemp().parent  # shared by every xdist worker of this session
    out = base / "saavn-tiny1-lazy"
    with open(base / "saavn-tiny1-lazy.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        preset = get_preset("tiny").with_(num_scenes=1)
        try:
            make_dataset(preset, out, seed=0, rirs="lazy", progress=False, workers=1)
        except UserError:  # left by an older saavn (another acoustics model version): make it anew
            shutil.rmtree(out)
            make_dataset(preset, out, seed=0, rirs="lazy", progress=False, workers=1)
    return out


def _get(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_saavn_up_trains_broadcasts_and_evaluates(small_tree, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "saavn:PVC",
           "--workers", "2", "--steps", "256", "--out", str(run), "--data-root", str(small_tree), "--num-envs", "2",
           "--eval-every", "2", "--eval-episodes", "2", "--eval-envs", "clean", "--set", "ppo.num_steps=16",
           "--set", "ppo.epochs=2", "--set", "env.max_steps=60"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    out_lines: list[str] = []
    threading.Thread(target=lambda: out_lines.extend(proc.stdout), daemon=True).start()
    beats: list[wire.Heartbeat] = []
    evals: list[wire.EvalResult] = []
    scraped: dict[str, str] = {}
    session = None
    try:
        deadline = time.monotonic() + 300  # generous: a loaded 2-core machine takes ~2 min (lazy RIRs at start)
        while not (run / "cluster.json").is_file():
            assert proc.poll() is None and time.monotonic() < deadline, "".join(out_lines)
            time.sleep(0.2)
        info = json.loads((run / "cluster.json").read_text())
        # the run's own CA (saavn up made RUN_DIR/certs): a client of another CA could not even open a session
        assert info["certs"] == str(run / "certs") and (run / "certs" / "operator.key").stat().st_mode & 0o077 == 0
        session = open_session(BusConfig(connect=[info["endpoint"]], shared_memory=False, role="operator",
                                         certs=info["certs"]))
        bus = RunBus(session, info["run_id"])
        bus.subscribe_heartbeats(lambda k, p: beats.append(wire.decode(p, wire.Heartbeat)))
        bus.subscribe_eval(lambda k, p: evals.append(wire.decode(p, wire.EvalResult)))
        ports = {c["name"]: c["metrics_port"] for c in info["children"]}
        while proc.poll() is None and time.monotonic() < deadline:
            for name, port in ports.items():
                if name not in scraped and name != "router":
                    try:
                        scraped[name] = _get(port)
                    except OSError:
                        pass
            time.sleep(0.5)
        rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
        if session is not None:
            session.close()
    text = "".join(out_lines)
    assert rc == 0, text
    # weights advanced: 256 steps / (2 workers × 2 envs × 16 steps) = 4 updates
    learner_v = max(b.policy_version for b in beats if b.role == "learner")
    assert learner_v >= 4, text
    ckpt = __import__("torch").load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["version"] == learner_v and ckpt["step"] >= 256
    # --num-envs is per worker, and the run config says so in one place (the learner counts updates with it)
    assert json.loads((run / "config.json").read_text())["dist"]["envs_per_worker"] == 2
    # both workers (unique ids) reported a version newer than the initial one in their heartbeats
    workers = {b.id for b in beats if b.role == "sim_worker"}
    assert len(workers) == 2
    for w in workers:
        assert max(b.policy_version for b in beats if b.id == w) >= 1, w
    # the evaluator published results (and the final test-split table was printed)
    assert evals and {e.split for e in evals} >= {"test_telephone"}
    # --eval-envs narrows the periodic evaluations only: the final test table has the attacked environments too
    assert {e.env for e in evals if e.split != "test_telephone"} == {"clean"}
    assert {"clean", "PVC_random", "P_fix"} <= {e.env for e in evals if e.split == "test_telephone"}
    assert "final evaluation" in text and (run / "eval" / "results.jsonl").is_file()
    assert "random (baseline)" in text  # the random-policy reference row of the final table
    # every service's metrics endpoint answered with its own metrics
    assert "saavn_learner_updates_total" in scraped["learner"]
    assert "saavn_eval_runs_total" in scraped["evaluator"]
    assert sum("saavn_worker_steps_sampled_total" in scraped.get(f"sim_worker-{i}", "") for i in (1, 2)) == 2
    # no child outlived the cluster
    for c in info["children"]:
        with pytest.raises(ProcessLookupError):
            os.kill(c["pid"], 0)


def test_without_the_final_evaluation_the_last_due_validation_is_not_cut(small_tree, tmp_path):
    """`saavn up --no-final-eval` waits for the evaluator to finish the validation it is running (and the last
    version's, when due) before it stops everyone: checkpoint selection (best.pt) sees the run's last points."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--workers", "2",
           "--steps", "384", "--out", str(run), "--data-root", str(small_tree), "--num-envs", "2", "--eval-every", "3",
           "--eval-episodes", "24", "--eval-envs", "clean", "--no-final-eval", "--set", "ppo.num_steps=16",
           "--set", "ppo.epochs=1", "--set", "env.max_steps=60"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                         cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "waiting for the evaluator's last validation" in res.stderr
    final = __import__("torch").load(run / "checkpoint.pt", weights_only=False)["version"]
    rows = [json.loads(ln) for ln in (run / "eval" / "results.jsonl").read_text().splitlines() if ln.strip()]
    validated = [r["policy_version"] for r in rows if r["split"] == "val_telephone" and r["policy_version"] >= 0]
    assert validated and max(validated) + 3 > final, (validated, final)  # no due version was left unscored
    assert json.loads((run / "eval" / "best.json").read_text())["version"] in validated
