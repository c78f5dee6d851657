"""bench/peers_sf.py's own arithmetic (the Sample Factory run itself needs its own interpreter: bench/peers.py):
the time to the SR target from every env's episode ends, and SF's flags carrying the tiny preset's PPO settings."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from peers_sf import _preset, first_time_at, sf_argv  # noqa: E402
from saavn_common.run_config import build_config  # noqa: E402


def test_time_to_target_merges_every_envs_episodes_in_time_order(tmp_path):
    # env a fails early and succeeds late, env b succeeds throughout; by time: 0 1 0 1 1 1 1 1 at t = 1 … 8. The
    # window of 4 first holds 3 successes at t = 5 (episodes 2-5), though env a alone has none by then
    a = [(1, 0), (3, 0), (6, 1), (8, 1)]
    b = [(2, 1), (4, 1), (5, 1), (7, 1)]
    for name, eps in (("a", a), ("b", b)):
        (tmp_path / f"episodes-1-{name}.jsonl").write_text(
            "".join(json.dumps({"t": 100.0 + t, "success": s}) + "\n" for t, s in eps))
    assert first_time_at(str(tmp_path), 100.0, 4, 0.75) == 5.0
    assert first_time_at(str(tmp_path), 100.0, 4, 1.0) == 7.0   # t = 4, 5, 6, 7 all succeeded
    assert first_time_at(str(tmp_path), 100.0, 20, 0.5) is None  # fewer episodes than the window


def test_sf_flags_carry_the_tiny_presets_ppo_settings():
    c = build_config("tiny", "avn", 1000, [], 0, "cpu", None)
    flags = dict(f[2:].split("=", 1) for f in sf_argv(1000, 0, "/tmp/x", "e") if "=" in f)
    p = c.ppo
    assert int(flags["num_workers"]) * int(flags["num_envs_per_worker"]) == c.num_envs
    assert int(flags["rollout"]) == p.num_steps and int(flags["num_epochs"]) == p.epochs
    assert int(flags["batch_size"]) * int(flags["num_batches_per_epoch"]) == p.num_steps * c.num_envs
    assert float(flags["learning_rate"]) == p.lr and float(flags["ppo_clip_ratio"]) == p.clip
    assert float(flags["exploration_loss_coeff"]) == p.entropy_coef and flags["rnn_type"] == "gru"
    assert int(flags["rnn_size"]) == c.model.hidden_size and int(flags["train_for_env_steps"]) == 1000


def test_sf_flags_follow_the_preset_the_bench_names(monkeypatch):
    # `bench/peers.py --preset heldout` hands the preset to SF's spawned workers through the environment
    monkeypatch.setenv("SAAVN_SF_PRESET", "heldout")
    c = build_config("heldout", "avn", 1000, [], 0, "cpu", None)
    # the encoder SF builds and the env its workers step are the held-out preset's (standardised audio input)
    assert _preset().model == c.model and _preset().model.audio_shift != 0.0 and _preset().env == c.env
    flags = dict(f[2:].split("=", 1) for f in sf_argv(1000, 0, "/tmp/x", "e") if "=" in f)
    assert int(flags["num_workers"]) * int(flags["num_envs_per_worker"]) == c.num_envs
    assert int(flags["rollout"]) == c.ppo.num_steps and float(flags["learning_rate"]) == c.ppo.lr
