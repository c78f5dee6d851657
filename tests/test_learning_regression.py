"""Learning regression check: AVN on a freshly generated tiny tree learns to find and stop on the goal.

The documented tiny result once stopped reproducing unnoticed (a generator change made the goal sound like its
neighbours); this check trains the real tiny preset in-process, a bounded budget on one core, and asserts a level
that every seed tried in bench/learning.py reaches with margin at that budget. Run by .ci/run
(`make test-learning`), outside the default `make test` because it takes a few minutes.
"""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate.make import make_dataset
from saavn_common.env.metrics import aggregate
from saavn_common.rl.run_eval import evaluate_run
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import build_config

pytestmark = [pytest.mark.learning, pytest.mark.timeout(900)]

STEPS = 120_000
TRAIN_SR = 0.6        # training SR over the last 50 episodes at STEPS
TEST_SR = 0.6         # test split, 48 episodes, sampled actions
RANDOM_SPL = 0.16     # random baseline (perfect stopping) on the tiny test split (docs/results.md)


def test_avn_learns_on_the_tiny_preset(tmp_path_factory, caplog):
    caplog.set_level(logging.WARNING)
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_dataset("tiny", root, progress=False)
    data = SoundSpacesData(root, "mp3d")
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
