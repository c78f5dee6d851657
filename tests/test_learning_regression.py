"""Learning regression check: AVN on a freshly generated tiny tree learns to find and stop on the goal.

The documented tiny result once stopped reproducing unnoticed (a generator change made the goal sound like its
neighbours); this check trains the real tiny preset in-process, a bounded budget on one core, and asserts a level
that every seed tried in bench/learning.py reaches with margin at that budget. Run by .ci/run
(`make test-learning`), outside the default `make test` because it takes a few minutes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate.make import make_dataset
from saavn_common.env.metrics import aggregate
from saavn_common.evaluation.run_dirs import evaluate_run
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import build_config

pytestmark = [pytest.mark.learning, pytest.mark.timeout(900)]

STEPS = 120_000
TRAIN_SR = 0.6        # training SR over the last 50 episodes at STEPS
TEST_SR = 0.6         # test split, 48 episodes, sampled actions
RANDOM_SPL = 0.16     # random baseline (perfect stopping) on the tiny test split (docs/results.md)


@pytest.fixture(scope="module")
def fresh_tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_dataset("tiny", root, progress=False)
    return root


def test_avn_learns_on_the_tiny_preset(fresh_tiny, tmp_path_factory, caplog):
    caplog.set_level(logging.WARNING)
    data = SoundSpacesData(fresh_tiny, "mp3d")
    cfg = build_config("tiny", "avn", STEPS, [], 0, "cpu", None)
    cfg = dataclasses.replace(cfg, log_every=10_000)
    out = tmp_path_factory.mktemp("run")
    tr = LocalTrainer(data, cfg, out, threads=1)
    tr.run()
    train_sr = aggregate(list(tr.episodes))["success"]["mean"]
    res = evaluate_run(out, data, "test_telephone", episodes=48, envs=("clean",))
    sr, spl = res["clean"]["success"]["mean"], res["clean"]["spl"]["mean"]
    curve = [(r["step"], round(r["success"], 2)) for r in tr.curve[::20]]
    assert train_sr >= TRAIN_SR, f"training SR {train_sr:.2f} < {TRAIN_SR} at {STEPS} steps; curve {curve}"
    assert sr >= TEST_SR and spl > 1.5 * RANDOM_SPL, f"test SR {sr:.2f} SPL {spl:.3f}; curve {curve}"
    assert torch.isfinite(torch.tensor([r["loss"] for r in tr.curve])).all()


CLAIM = Path(__file__).resolve().parents[1] / "docs" / "results" / "claim" / "claim.json"


@pytest.mark.skipif(not CLAIM.is_file(), reason="no published equal-budget results (bench/claim.py) yet")
@pytest.mark.parametrize("run", ["pvc-s0", "avn-s0"])
def test_shipped_checkpoints_reproduce_the_published_cells(fresh_tiny, run):
    """docs/results.md's cells from the shipped checkpoint on a freshly generated tiny tree, within 2 s.e. The tiny
    table was scored before the protocol's category pool became the training pool ('heard'): its attacked cells are
    re-scored with the whole bank (``[pool=all]``), the protocol they were published with."""
    pub = json.loads(CLAIM.read_text())
    ship = CLAIM.parents[1] / "checkpoints"
    cells = pub["runs"][run]["cells"]
    cmd = [sys.executable, "-m", "services.app.cli", "eval", "--checkpoint", str(ship / f"{run}.pt"),
           "--attacker-from", str(ship / "pvc-s0.pt"), "--data-root", str(fresh_tiny), "--envs",
           "clean,PVC_random[pool=all],PVC_learned[pool=all]", "--episodes", str(pub["episodes"]), "--seeds",
           str(pub["eval_seeds"]), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = {e["env"].split("[")[0]: e["policies"]["agent"]["metrics"] for e in json.loads(out.stdout)["envs"]}
    for env, published in (("clean", cells["clean"]), ("PVC_random", cells["PVC_random"]),
                           ("PVC_learned", cells["PVC_learned@s0"])):
        for m in ("spl", "success"):
            tol = 2 * max(published[m]["se"], got[env][m]["se"], 1e-3)
            assert abs(got[env][m]["mean"] - published[m]["mean"]) <= tol, (run, env, m, got[env][m], published[m])
