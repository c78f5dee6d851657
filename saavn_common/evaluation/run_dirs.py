"""Evaluate a finished run directory (local or distributed) on a split: its checkpoint's agent, clean and attacked.

Both trainers write ``config.json`` and ``checkpoint.pt`` with the same ``agent`` / ``attacker`` state dicts, so one
loader serves both and runs trained either way are scored by the very same episodes (``evaluation.evaluate``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from saavn_common import config as cfgmod
from saavn_common.env.config import EnvConfig
from saavn_common.errors import UserError
from saavn_common.rl.checkpoint import read_checkpoint
from saavn_common.rl.networks import AgentNet, AttackerPolicy

# evaluation environments by name: the env config a run's own env config turns into
EVAL_ENVS = ("clean", "PVC_random")


@dataclass
class RunModels:
    cfg: object
    """the run's TrainConfig (local) or ClusterConfig (distributed)."""
    agent: AgentNet
    attacker: AttackerPolicy | None
    steps: int


def load_run(run_dir: Path, data, device: torch.device) -> RunModels:
    """The trained networks of ``run_dir`` (config.json + checkpoint.pt)."""
    from saavn_common.run_config import ClusterConfig, TrainConfig, saved_config
    from saavn_common.rl.parts import RunParts

    run_dir = Path(run_dir)
    try:
        raw = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{run_dir}: no readable config.json ({exc})") from None
    cfg = cfgmod.from_dict(ClusterConfig if "dist" in raw else TrainConfig, saved_config(raw))
    models = RunParts.build(cfg, data, device)
    models.close_env()
    st = read_checkpoint(run_dir / "checkpoint.pt", device)
    models.agent.load_state_dict(st["agent"])
    if models.attacker is not None and st.get("attacker") is not None:
        models.attacker.load_state_dict(st["attacker"])
    return RunModels(cfg, models.agent, models.attacker, int(st["step"]))


def eval_env(name: str, base: EnvConfig, num_attackers: int) -> EnvConfig:
    """A protocol env without a learned attacker (``clean``, ``PVC_random``, any ``X_fix`` / ``X_random``; see
    :mod:`.eval_envs`): the same environment for every run, whatever its variant."""
    from saavn_common.evaluation import envs as eval_envs

    if name == eval_envs.LEARNED or eval_envs.learned_letters(name):
        raise UserError(f"evaluation environment {name!r} needs a learned attacker: use `saavn eval`")
    try:
        return eval_envs.protocol_env(name, base, num_attackers)[0]
    except UserError as exc:
        raise UserError(f"unknown evaluation environment {name!r} ({exc})") from None


def evaluate_run(run_dir: Path, data, split: str, episodes: int = 100, envs: tuple[str, ...] = EVAL_ENVS,
                 seed: int = 1, num_envs: int = 8, device: torch.device | None = None,
                 random_baseline: bool = False) -> dict[str, dict]:
    """{env name: aggregated metrics} for the run's agent (and ``random/<env>`` rows when asked)."""
    from saavn_common.evaluation.rollouts import evaluate

    dev = device or torch.device("cpu")
    run = load_run(run_dir, data, dev)
    out: dict[str, dict] = {}
    for name in envs:
        env_cfg = eval_env(name, run.cfg.env, run.cfg.num_attackers)
        torch.manual_seed(seed)  # the policy samples its actions: same draws for every run and rerun
        out[name] = evaluate(data, split, env_cfg, run.agent, None, episodes, num_envs, seed, dev)
        if random_baseline:
            out[f"random/{name}"] = evaluate(data, split, env_cfg, None, None, episodes, num_envs, seed, dev)
    return out
