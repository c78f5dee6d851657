import dataclasses

import pytest
import torch

from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.train_local import LocalTrainer, TrainConfig, evaluate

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


def test_resume_continues_exactly(tmp_path):
    full = LocalTrainer(_world(), _cfg("saavn:PVC", steps=64), tmp_path / "full")
    full.run()
    part = LocalTrainer(_world(), _cfg("saavn:PVC", steps=32), tmp_path / "part")
    part.run()
    resumed = LocalTrainer(_world(), _cfg("saavn:PVC", steps=64), tmp_path / "part")
    resumed.run(resume=True)
    assert resumed.step == full.step == 64 and resumed.update == full.update == 4
    for a, b in zip(full.agent.parameters(), resumed.agent.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(full.attacker.parameters(), resumed.attacker.parameters()):
        assert torch.equal(a, b)
    assert [r["step"] for r in resumed.curve] == [r["step"] for r in full.curve]
    assert [r["loss"] for r in resumed.curve] == [r["loss"] for r in full.curve]
