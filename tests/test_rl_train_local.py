import dataclasses

import pytest
import torch

from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.evaluation.rollouts import evaluate
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import TrainConfig

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from env_world import nine_node_world as _world



def _cfg(variant: str, **kw) -> TrainConfig:
    ppo = dataclasses.replace(PPOConfig(), num_steps=8, threads=1, sa_steps=1)
    return TrainConfig(variant=variant, steps=kw.pop("steps", 32), num_envs=2, seed=3, ckpt_every=kw.pop("ckpt", 2),
                       eval_episodes=4, model=ModelConfig.preset("small"), ppo=ppo, device="cpu", **kw)


@pytest.mark.parametrize("variant", ["avn", "saavn:PVC", "saavn:P,V=0.3,C=person6", "idl", "sa-mdp"])
def test_local_training_runs_each_variant(tmp_path, variant):
    tr = LocalTrainer(_world(), _cfg(variant, steps=16), tmp_path)
    last = tr.run()
    assert tr.step == 16 and tr.update == 1 and last["step"] == 16
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "learning_curve.png").is_file()
    if variant.startswith("saavn") or variant == "idl":
        assert tr.attacker is not None and tr.learned.any()
    res = evaluate(_world(), "", dataclasses.replace(tr.env_cfg), tr.agent, tr.attacker, 4, 2, 0,
                   torch.device("cpu"))
    assert res["episodes"]["n"] == 4 and 0.0 <= res["success"]["mean"] <= 1.0


@pytest.mark.parametrize("variant,split_steps", [("saavn:PVC", 32), ("avn", 48)])
def test_resume_replays_the_uninterrupted_curve(tmp_path, variant, split_steps):
    """A run stopped at any update (here off the checkpoint period, episodes in flight) and resumed gives the very
    curve of the uninterrupted run: every row (returns, SR, losses), the parameters and the optimiser."""
    full = LocalTrainer(_world(), _cfg(variant, steps=96, ckpt=4), tmp_path / "full")
    full.run()
    part = LocalTrainer(_world(), _cfg(variant, steps=split_steps, ckpt=4), tmp_path / "part")
    part.run()
    assert part.update % 4 != 0 and any(s.stats.steps for s in part.venv.sims)  # really mid-period, mid-episode
    resumed = LocalTrainer(_world(), _cfg(variant, steps=96, ckpt=4), tmp_path / "part")
    resumed.run(resume=True)
    assert resumed.step == full.step == 96 and resumed.update == full.update == 6
    for a, b in zip(full.agent.parameters(), resumed.agent.parameters()):
        assert torch.equal(a, b)
    if full.attacker is not None:
        for a, b in zip(full.attacker.parameters(), resumed.attacker.parameters()):
            assert torch.equal(a, b)
    drop = ("steps_per_s",)
    rows = lambda tr: [{k: v for k, v in r.items() if k not in drop} for r in tr.curve]  # noqa: E731
    assert rows(resumed) == rows(full)
    assert [r["episodes"] for r in full.curve][-1] > 0
