"""In a real browser: TensorBoard served on loopback from a saavn run's event files, headless Chromium renders
its Scalars page, and saavn's training tags are on it (the screenshot is kept when SAAVN_BROWSER_SCREENSHOT names
a path). Marked `browser`: run by .ci/run, not by `make test`."""

from __future__ import annotations

import dataclasses
import os
import shutil

import pytest

from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import TrainConfig

import rl_helpers  # noqa: F401
from env_world import nine_node_world
from system_tools import require_tool
from tensorboard_browser import SCALARS, serve, shoot

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

PNG = b"\x89PNG\r\n\x1a\n"


def test_tensorboard_scalars_page_shows_saavns_training_tags_in_headless_chromium(tmp_path):
    chrome = require_tool("chromium")
    pytest.importorskip("playwright.sync_api", reason="playwright (the test extra) is not installed")
    ppo = dataclasses.replace(PPOConfig(), num_steps=8, threads=1)
    cfg = TrainConfig(variant="saavn:PVC", steps=64, num_envs=2, seed=3, ckpt_every=2, eval_episodes=0,
                      model=ModelConfig.preset("small"), ppo=ppo, device="cpu")
    LocalTrainer(nine_node_world(), cfg, tmp_path / "run").run()
    png = tmp_path / "scalars.png"
    tags = ("approx_kl/agent", "entropy/cat", "optim/lr", "perf/steps_per_s", "policy_loss/agent", "train/spl",
            "train/success_rate")
    with serve(tmp_path / "run" / "tensorboard") as base:
        seen = shoot(chrome, f"{base}/{SCALARS}", png, tags)
    assert seen == {t: True for t in tags}, seen   # every card title rendered and on screen
    data = png.read_bytes()
    assert data[:8] == PNG and len(data) > 20_000   # a rendered page, not a blank one
    if os.environ.get("SAAVN_BROWSER_SCREENSHOT"):
        shutil.copy2(png, os.environ["SAAVN_BROWSER_SCREENSHOT"])
