import dataclasses

import numpy as np
import pytest
import torch

from saavn_common.data import Scene
from saavn_common.env.sim import EnvSource
from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.train_local import LocalTrainer, TrainConfig, evaluate

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from env_world import episode, grid_graph, sound_bank, synthetic_rir


def _world() -> EnvSource:
    def obs_fn(node: int, theta: int) -> dict:
        return {"depth": np.full((40, 40, 1), (node % 10) / 10 + theta / 3600, np.float32)}

    scene = Scene.from_graph("grid", grid_graph(3, 3), 1.0, rir_fn=lambda r, s, a: synthetic_rir(r, s, a),
                             obs_fn=obs_fn)
    eps = [episode(scene, s, 0, g, eid=str(i)) for i, (s, g) in enumerate([(0, 8), (2, 6), (4, 0), (7, 1)])]
    return EnvSource.from_scenes([scene], sound_bank(), 16000, eps)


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
