"""TensorBoard event files: what the learner / local trainer and the evaluator write, read back with TensorBoard's
own reader (``EventAccumulator``), the way TensorBoard's scalars page loads them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import TrainConfig
from saavn_common.tensorboard_log import RunBoard, open_hint

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from env_world import nine_node_world


def read_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})  # 0: keep every point
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_training_writes_losses_kl_entropy_lr_sr_spl_and_steps_per_s_at_each_update(tmp_path):
    ppo = dataclasses.replace(PPOConfig(), num_steps=8, threads=1)
    cfg = TrainConfig(variant="saavn:PVC", steps=48, num_envs=2, seed=3, ckpt_every=2, eval_episodes=0,
                      model=ModelConfig.preset("small"), ppo=ppo, device="cpu")
    tr = LocalTrainer(nine_node_world(), cfg, tmp_path)
    tr.run()
    got = read_scalars(tmp_path / "tensorboard" / "train")
    steps = [r["step"] for r in tr.curve]
    assert steps == [16, 32, 48]
    for tag in ("policy_loss/agent", "value_loss/agent", "approx_kl/agent", "entropy/agent", "clipfrac/agent",
                "policy_loss/pos", "entropy/cat", "loss/total", "optim/lr", "perf/steps_per_s"):
        assert [s for s, _ in got[tag]] == steps, tag
    assert got["optim/lr"][0][1] > 0
    # SR/SPL/return exist once episodes have finished (a NaN running mean is not written)
    assert {"train/success_rate", "train/spl", "train/r_mean"} <= set(got)
    assert all(0.0 <= v <= 1.0 for _, v in got["train/spl"])
    assert abs(got["approx_kl/agent"][-1][1] - tr.curve[-1]["agent/approx_kl"]) < 1e-6


def test_evaluation_results_are_scalars_per_split_env_and_metric_at_the_versions_step(tmp_path):
    board = RunBoard(tmp_path, "eval")
    for version, steps, spl in ((1, 1000, 0.25), (2, 2000, 0.5)):
        for env in ("clean", "PVC_random"):
            board.eval_result("val_telephone", env, steps, version, {"spl": spl, "success": 1.0, "dtg": float("nan")})
    board.eval_result("val_telephone", "clean", -1, -1, {"spl": 0.1})  # the random baseline: no training step
    board.close()
    got = read_scalars(tmp_path / "tensorboard" / "eval")
    assert got["eval_val_telephone/clean/spl"] == [(1000, 0.25), (2000, 0.5)]
    assert [s for s, _ in got["eval_val_telephone/PVC_random/success"]] == [1000, 2000]
    assert got["eval_val_telephone/policy_version"][-1] == (2000, 2.0)
    assert "eval_val_telephone/clean/dtg" not in got   # NaN points are left out, not drawn as gaps of garbage


def test_SAAVN_TENSORBOARD_0_writes_no_event_files(tmp_path, monkeypatch):
    monkeypatch.setenv("SAAVN_TENSORBOARD", "0")
    board = RunBoard(tmp_path, "train")
    board.training_row({"step": 8, "agent/policy_loss": 0.1})
    board.close()
    assert not (tmp_path / "tensorboard").exists()


def test_the_open_hint_serves_the_runs_tensorboard_directory_on_loopback(tmp_path):
    hint = open_hint(tmp_path)
    assert f"--logdir {tmp_path / 'tensorboard'}" in hint and "--host 127.0.0.1" in hint
