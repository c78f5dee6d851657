"""The evaluator process against a real zenoh router: the test plays the learner (run config + weights on the
queryables, weight broadcasts, control messages) over loopback, on a small generated data tree."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
import torch

from saavn_common.bus.channels import RunBus
from saavn_common.bus.recording import read_episodes
from services.app.episode_maps import render_run
from saavn_common.bus.session import BusConfig, free_port, open_session
from saavn_common.rl.networks import module_arrays
from saavn_common.rl.checkpoint import read_checkpoint
from saavn_common.bus.wire import Control, EvalResult, Heartbeat, RunConfig, Weights, decode
from saavn_common.config import to_dict
from saavn_common.data import SoundSpacesData
from saavn_common.env.vector import VectorEnv
from saavn_common.rl.actor import build_models
from saavn_common.run_config import build_cluster_config
from saavn_common.rl.variants import parse_variant
from saavn_common.evaluation.envs import DEFAULT_ENVS
from shared_trees import tiny_four_episode_tree

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
# one small house, 4 episodes per split, RIRs synthesised on first use (seconds to generate instead of minutes)

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def data_root(tmp_path_factory) -> Path:
    return tiny_four_episode_tree(tmp_path_factory)


class Learner:
    """Stand-in for the learner: a router-mode session that serves the config and weights of a real net."""

    def __init__(self, data_root: Path, run_id: str, variant: str = "saavn:PVC") -> None:
        self.run_id, self.port = run_id, free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.cfg = build_cluster_config("tiny", variant, 10_000, ["env.max_steps=40"], device="cpu")
        data = SoundSpacesData(data_root, self.cfg.dataset)
        env_cfg = parse_variant(variant).env_config(self.cfg.env, self.cfg.num_attackers)
        torch.manual_seed(0)
        self.models = build_models(VectorEnv(data, self.cfg.train_split, 1, env_cfg), self.cfg.model,
                                   torch.device("cpu"))
        self.session = open_session(BusConfig(mode="router", listen=[self.endpoint]))
        self.bus = RunBus(self.session, run_id)
        self.bus.serve_config(RunConfig(run_id=run_id, config=json.dumps(to_dict(self.cfg))))
        self.bus.serve_latest_weights()
        self.results: list[EvalResult] = []
        self.heartbeats: list[Heartbeat] = []
        self._lock = threading.Lock()
        self.bus.subscribe_eval(lambda k, p: self._keep(self.results, decode(p, EvalResult, run_id=run_id)))
        self.bus.subscribe_heartbeats(lambda k, p: self._keep(self.heartbeats, decode(p, Heartbeat)))

    def _keep(self, into: list, msg) -> None:
        with self._lock:
            into.append(msg)

    def publish(self, version: int) -> None:
        tensors = {"agent": module_arrays(self.models.agent), "attacker": module_arrays(self.models.attacker)}
        self.bus.publish_weights(Weights(run_id=self.run_id, version=version, tensors=tensors,
                                         steps=1000 * version))

    def evaluated(self, split: str = "val_telephone") -> dict[int, set[str]]:
        with self._lock:
            out: dict[int, set[str]] = {}
            for r in self.results:
                if r.split == split:
                    out.setdefault(r.policy_version, set()).add(r.env)
            return out

    def close(self) -> None:
        self.bus.close()
        self.session.close()


@pytest.fixture
def learner(data_root):
    ln = Learner(data_root, "evtest")
    yield ln
    ln.close()


def evaluator_cmd(ln: Learner, data_root: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.evaluator", "--connect", ln.endpoint, "--run-id", ln.run_id,
            "--data-root", str(data_root), "--out", str(out), "--metrics-port", "0", "--num-envs", "2",
            "--episodes", "2", "--threads", "1", *extra]


def wait_until(pred, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        if proc is not None and proc.poll() is not None:
            return pred()
        time.sleep(0.1)
    return pred()


def test_once_evaluates_every_env_and_writes_results_table_plot_recordings_and_tensorboard(learner, data_root, tmp_path):
    learner.publish(4)
    out = tmp_path / "run"
    proc = subprocess.run(evaluator_cmd(learner, data_root, out, "--once", "--wait-s", "20"), cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    every = [json.loads(ln) for ln in (out / "eval" / "results.jsonl").read_text().splitlines()]
    rows = [r for r in every if r["variant"] != "random"]
    base = [r for r in every if r["variant"] == "random"]  # the random-policy reference, once per env
    assert [r["env"] for r in rows] == list(DEFAULT_ENVS)
    assert [r["env"] for r in base] == list(DEFAULT_ENVS) and all(r["policy_version"] == -1 for r in base)
    # one clean rollout of the random policy is the reference of every env (it acts on nothing it hears)
    assert all(r["metrics"] == base[0]["metrics"] for r in base)
    assert "one clean rollout, the reference of clean, P_fix" in proc.stderr
    assert all(r["policy_version"] == 4 and r["steps"] == 4000 and r["split"] == "val_telephone"
               and r["episodes"] == 2 and r["variant"] == "saavn:PVC" for r in rows)
    assert all(0.0 <= r["metrics"]["spl"] <= 1.0 and r["metrics"]["r_mean"] is not None for r in rows)
    csv_lines = (out / "eval" / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 2 * len(DEFAULT_ENVS)
    table = (out / "eval" / "table.md").read_text()
    assert "random (baseline)" in table
    assert "saavn:PVC @ v4" in table and "learned PVC" in table and " / " in table
    assert (out / "eval" / "learning_curve.png").read_bytes()[:8] == PNG
    assert "SPL" in proc.stderr and "| policy |" in proc.stderr  # the table is logged too
    # every env was also published on the bus
    assert wait_until(lambda: learner.evaluated().get(4) == set(DEFAULT_ENVS), 5.0)
    # sampled episodes: two per env, replayable without the data root
    eps = list(read_episodes(out))
    assert {ep.env for ep, _ in eps} == set(DEFAULT_ENVS)
    assert all(len(ep.agent["nodes"]) == len(ep.actions) + 1 == ep.metrics["length"] + 1 for ep, _ in eps)
    attacked = [ep for ep, _ in eps if ep.env != "clean"]
    assert all(len(ep.attackers) == 1 and len(ep.attackers[0]["nodes"]) == len(ep.actions) + 1 for ep in attacked)
    pngs = render_run(out, limit=2)  # what `saavn episodes render RUN_DIR` draws
    assert len(pngs) == 2 and all(p.read_bytes()[:8] == PNG for p in pngs)
    # and TensorBoard: every metric of every env at the version's step (read back with TensorBoard's reader)
    from test_tensorboard_events import read_scalars
    tb = read_scalars(out / "tensorboard" / "eval")
    assert all(tb[f"eval_val_telephone/{env}/spl"] == [(4000, pytest.approx(r["metrics"]["spl"]))]
               for env, r in zip(DEFAULT_ENVS, rows))


def test_follows_versions_every_e_serves_on_demand_test_eval_metrics_and_stops(learner, data_root, tmp_path):
    learner.publish(1)
    out = tmp_path / "run"
    cmd = evaluator_cmd(learner, data_root, out, "--every", "2", "--envs", "clean,learned", "--record", "0")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_until(lambda: learner.evaluated().get(1) == {"clean", "learned"}, 60, proc), "v1 not evaluated"
        learner.publish(2)   # not due (every 2)
        learner.publish(3)   # due
        assert wait_until(lambda: 3 in learner.evaluated(), 30, proc), "v3 not evaluated"
        learner.bus.send_control(Control(run_id=learner.run_id, command="eval", target="evaluator",
                                         split="test_telephone", envs="clean", episodes=1))
        assert wait_until(lambda: learner.evaluated("test_telephone") == {3: {"clean"}}, 30, proc)
        # liveness and Prometheus: the heartbeat names the metrics port
        assert wait_until(lambda: any(h.metrics_port for h in learner.heartbeats), 10, proc)
        port = next(h.metrics_port for h in learner.heartbeats if h.metrics_port)
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        rid = learner.run_id  # every series carries the run_id label (exposition sorts the labels)
        assert f'saavn_eval_spl_ratio{{env="learned",run_id="{rid}",split="val_telephone"}}' in text
        assert f'saavn_eval_policy_version{{run_id="{rid}"}} 3.0' in text
        learner.bus.send_control(Control(run_id=learner.run_id, command="stop"))
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = proc.stdout.read()
    assert sorted(learner.evaluated()) == [1, 3], log[-3000:]
    rows = [json.loads(ln) for ln in (out / "eval" / "results.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["variant"] != "random"]  # baseline rows are checked in the --once test
    assert {(r["policy_version"], r["split"], r["env"]) for r in rows} == {
        (1, "val_telephone", "clean"), (1, "val_telephone", "learned"), (3, "val_telephone", "clean"),
        (3, "val_telephone", "learned"), (3, "test_telephone", "clean")}
    assert "**test_telephone**" in (out / "eval" / "table.md").read_text()
    # the best validation checkpoint: the version with the highest clean SPL on val, loadable as a checkpoint
    best = json.loads((out / "eval" / "best.json").read_text())
    clean = {r["policy_version"]: r["metrics"]["spl"] for r in rows
             if r["split"] == "val_telephone" and r["env"] == "clean"}
    assert best["version"] == max(clean, key=lambda v: (clean[v], -v)) and best["split"] == "val_telephone"
    ckpt = read_checkpoint(out / "checkpoints" / "best.pt", torch.device("cpu"))
    assert ckpt["best"]["version"] == best["version"] and set(ckpt["agent"]) == set(learner.models.agent.state_dict())


def test_once_without_a_learner_is_a_one_line_error(data_root, tmp_path):
    port = free_port()
    session = open_session(BusConfig(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        proc = subprocess.run([sys.executable, "-m", "services.evaluator", "--connect", f"tcp/127.0.0.1:{port}",
                               "--run-id", "nobody", "--data-root", str(data_root), "--out", str(tmp_path),
                               "--once", "--wait-s", "2"], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
    finally:
        session.close()
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("error: run nobody:")


def test_a_broken_sound_file_is_one_line_and_exit_2_not_a_traceback(learner, data_root, tmp_path):
    """A 10-byte wav in the sound bank: the evaluator that meets it mid-evaluation names the file and exits 2."""
    import shutil

    bad = tmp_path / "data"
    shutil.copytree(data_root, bad, copy_function=os.symlink)  # a symlink farm of the shared tree
    for wav in (bad / "sounds").rglob("*.wav"):
        wav.unlink()
        wav.write_bytes(b"RIFF\x00\x00\x00\x00WA")  # 10 bytes
    learner.publish(1)
    proc = subprocess.run(evaluator_cmd(learner, bad, tmp_path / "run", "--envs", "clean", "--record", "0"),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and ".wav" in last, last


def test_an_attacker_cannot_change_an_episode_of_the_random_baseline(data_root):
    """Why the evaluator scores the random policy once: with the same seed its episodes are the same, clean or with
    attackers moving, changing volume and category."""
    from saavn_common.evaluation.envs import resolve
    from saavn_common.evaluation.rollouts import evaluate

    cfg = build_cluster_config("tiny", "saavn:PVC", 1000)
    data = SoundSpacesData(data_root, "mp3d")
    clean, attacked = resolve(["clean", "PVC_random"], cfg.env, parse_variant("saavn:PVC"), cfg.num_attackers,
                              sounds=data.sounds)
    runs = [evaluate(data, "val_telephone", e.cfg, None, None, 4, 2, 7, torch.device("cpu")) for e in (clean, attacked)]
    assert attacked.cfg.num_attackers >= 1
    assert runs[0] == runs[1]
