"""A learner that starts a new life sets the previous life's `best.*` aside when it names a version this life
trains again (issue 22): after a kill -9 before a checkpoint, version numbers are reused for other weights."""

import json

from services.learner.rundir import set_aside_lost_best


def _best(out, version: int, epoch: int = 7) -> None:
    (out / "eval").mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    (out / "eval" / "best.json").write_text(json.dumps({"version": version, "epoch": epoch, "spl": 0.5}))
    (out / "checkpoints" / "best.pt").write_bytes(b"weights")


def test_a_fresh_life_without_a_checkpoint_sets_every_best_aside(tmp_path):
    _best(tmp_path, 12)
    moved = set_aside_lost_best(tmp_path, None)
    assert sorted(p.name for p in moved) == ["best.lost-e7.json", "best.lost-e7.pt"]
    assert not (tmp_path / "eval" / "best.json").exists() and not (tmp_path / "checkpoints" / "best.pt").exists()
    assert json.loads((tmp_path / "eval" / "best.lost-e7.json").read_text())["version"] == 12


def test_a_best_above_the_resumed_version_is_set_aside_one_at_or_below_is_kept(tmp_path):
    _best(tmp_path, 25)
    assert set_aside_lost_best(tmp_path, 20)                     # v25 of the lost stretch: v21.. are retrained
    _best(tmp_path, 15)
    assert set_aside_lost_best(tmp_path, 20) == []               # v15: the resumed v20 descends from it
    assert (tmp_path / "eval" / "best.json").is_file()


def test_no_best_nothing_to_do(tmp_path):
    assert set_aside_lost_best(tmp_path, None) == []


# --- init_agent: the attacker joins a trained agent (issue 20's delayed-attacker runs) -----------------------------

def _learner_parts(tmp_path, steps: int = 819_200):
    """What start_from_agent reads of a Learner: its real nets, PPO learner and run config (no bus needed)."""
    import dataclasses
    from types import SimpleNamespace

    import torch

    from saavn_common.rl.ppo import PPOLearner
    from saavn_common.run_config import ClusterConfig
    from tests.rl_helpers import small_nets

    agent, attacker = small_nets()
    cfg = dataclasses.replace(ClusterConfig(), steps=steps)
    return SimpleNamespace(agent=agent, attacker=attacker, cfg=cfg, ppo=PPOLearner(agent, attacker, cfg.ppo),
                           device=torch.device("cpu"), out=tmp_path, step=0, version=0, update=0, per_update=1024)


def test_a_run_started_from_a_trained_agent_takes_its_weights_step_and_version(tmp_path):
    import torch

    from saavn_common.rl.checkpoint import write_checkpoint
    from services.learner.rundir import start_from_agent
    from tests.rl_helpers import small_nets

    trained, _ = small_nets()
    with torch.no_grad():
        for p in trained.parameters():
            p.add_(0.5)                                          # weights unlike a fresh init
    src = tmp_path / "avn-s2.pt"
    write_checkpoint(src, {"agent": trained.state_dict(), "attacker": None,
                           "best": {"version": 1050, "steps": 537_600, "spl": 0.54}})
    ln = _learner_parts(tmp_path / "run")
    ln.out.mkdir()
    rec = start_from_agent(ln, src)
    assert (ln.step, ln.version, ln.update) == (537_600, 1050, 0)
    for a, b in zip(ln.agent.state_dict().values(), trained.state_dict().values()):
        assert torch.equal(a, b)
    saved = json.loads((ln.out / "init_agent.json").read_text())
    assert saved == rec and len(saved["sha256"]) == 64 and saved["best"]["spl"] == 0.54


def test_an_agent_of_another_model_or_past_the_budget_is_one_clear_error(tmp_path):
    import pytest

    from saavn_common.errors import UserError
    from saavn_common.rl.checkpoint import write_checkpoint
    from services.learner.rundir import start_from_agent
    from tests.rl_helpers import small_nets

    other, _ = small_nets(hidden_size=32)
    write_checkpoint(tmp_path / "other.pt", {"agent": other.state_dict(), "best": {"version": 1, "steps": 512}})
    with pytest.raises(UserError, match="does not fit this run's model"):
        start_from_agent(_learner_parts(tmp_path), tmp_path / "other.pt")
    same, _ = small_nets()
    write_checkpoint(tmp_path / "late.pt", {"agent": same.state_dict(), "best": {"version": 9, "steps": 900_000}})
    with pytest.raises(UserError, match="not below the run's budget"):
        start_from_agent(_learner_parts(tmp_path), tmp_path / "late.pt")
