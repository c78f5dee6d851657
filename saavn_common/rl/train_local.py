"""Single-process SAAVN trainer: VectorEnv + networks + joint PPO update in one process (debugging, small runs).

Run directory layout::

    RUN_DIR/config.json        the resolved TrainConfig
    RUN_DIR/checkpoint.pt      model + optimiser + RNG + counters + env state (atomic; every ckpt_every updates)
    RUN_DIR/curve.jsonl        learning curve, one row per update (appended; see rl/curve.py)
    RUN_DIR/learning_curve.png return / SR / SPL against steps
    RUN_DIR/eval.json          final evaluation on the test split (clean and attacked, plus the random baseline)

Exact resume: the checkpoint holds the environments' state (RNG streams, episodes in flight, poses) and the actor's
(last observation, recurrent states), so ``--resume`` continues mid-episode and replays the uninterrupted run bit for
bit (CPU), whatever update the previous run stopped at.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import random
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_write_text
from ..config import to_dict
from ..device import resolve_device
from ..env.config import AttackerConfig, EnvConfig
from ..errors import ConfigError, UserError
from ..run_config import TrainConfig
from .curve import Curve, update_row
from .checkpoint import read_checkpoint, restore_training, rng_state, training_state, write_checkpoint
from saavn_common.evaluation.rollouts import evaluate
from .networks import AttackerPolicy
from .parts import SA_SEED_OFFSET, RunParts
from .trajectory import RolloutStorage, batch_from_chunks
from .update_stats import UpdateStats
from .variants import Variant, parse_variant

log = logging.getLogger(__name__)


class LocalTrainer:
    """Owns the env, the nets, the learner and the counters of one run; ``run()`` trains until ``cfg.steps``."""

    def __init__(self, data, cfg: TrainConfig, out: Path, threads: int | None = None) -> None:
        self.cfg, self.out, self.data = cfg, Path(out), data
        if not parse_variant(cfg.variant).trains:
            raise ConfigError("variant 'random' has nothing to train; use it with `saavn train --local --eval-only`")
        torch.set_num_threads(threads or cfg.ppo.threads)
        self.device = resolve_device(cfg.device)
        self._seed_all(cfg.seed)
        parts = RunParts.build(cfg, data, self.device, num_envs=cfg.num_envs)
        self.variant: Variant = parts.variant
        self.env_cfg, self.venv = parts.env_cfg, parts.venv
        self.agent, self.attacker = parts.agent, parts.attacker
        self.N = self.venv.num_attackers
        if self.attacker is not None:
            self.learned = parts.learned
        self.sa = parts.sa_mdp
        self.total_updates = max(1, cfg.steps // (cfg.ppo.num_steps * cfg.num_envs))
        self.learner = parts.ppo_learner(self.total_updates)
        self.storage = RolloutStorage(parts.chunk_spec(), cfg.num_envs)
        self.step = 0
        self.update = 0
        self.log = Curve(self.out, cfg.variant)
        self.episodes: deque[dict] = deque(maxlen=cfg.window)
        self.actor = parts.actor()
        self.sa_gen = self.actor.sa[1] if self.sa else torch.Generator().manual_seed(cfg.seed + SA_SEED_OFFSET)

    @property
    def curve(self) -> list[dict]:
        return self.log.rows

    # --- state ------------------------------------------------------------------------------------------------
    @staticmethod
    def _seed_all(seed: int) -> None:
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)

    def state_dict(self) -> dict:
        rng = rng_state()
        rng["sa"] = self.sa_gen.get_state()
        return training_state(self.agent, self.attacker, self.learner, step=self.step, update=self.update,
                              episodes=self.episodes, config=to_dict(self.cfg), rng=rng, actor=self.actor.state_dict())

    def save(self) -> None:
        write_checkpoint(self.out / "checkpoint.pt", self.state_dict())
        self.log.plot()

    def load(self, path: Path) -> None:
        st = read_checkpoint(path, self.device)
        self.step, self.update, self.episodes = restore_training(st, self.agent, self.attacker, self.learner, self.log,
                                                                 self.cfg.window)
        self.sa_gen.set_state(st["rng"]["sa"])
        if "actor" not in st:
            raise UserError(f"{path} predates exact resume (no environment state); start a new run")
        self.actor.load_state_dict(st["actor"])

    # --- rollout + update -------------------------------------------------------------------------------------
    def _rollout(self) -> None:
        self.episodes.extend(self.actor.rollout(self.storage))
        self.step += self.cfg.ppo.num_steps * self.cfg.num_envs

    def run(self, resume: bool = False) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        ckpt = self.out / "checkpoint.pt"
        if resume:
            if not ckpt.is_file():
                raise UserError(f"--resume: no checkpoint at {ckpt}")
            self.load(ckpt)
            log.info("resumed %s at step %d (update %d)", self.out, self.step, self.update)
        else:
            self.actor.restart(self.cfg.seed * 1_000_003)
            self.log.start(None)
        atomic_write_text(self.out / "config.json", json.dumps(to_dict(self.cfg), indent=1))
        t0, s0 = time.time(), self.step
        while self.step < self.cfg.steps:
            self._rollout()
            learned = self.learned if self.attacker is not None else None
            batch = batch_from_chunks([self.storage.chunk()], learned).to(self.device)  # the learner's path, one chunk
            stats = self.learner.update(batch)
            self.update += 1
            row = self._progress(stats, (self.step - s0) / max(time.time() - t0, 1e-9))
            self.log.append(row)
            if self.update % self.cfg.ckpt_every == 0 or self.step >= self.cfg.steps:
                self.save()
        return self.curve[-1] if self.curve else {}

    def _progress(self, stats: UpdateStats, sps: float) -> dict:
        row = update_row(self.step, self.update, self.episodes, stats, steps_per_s=sps)
        if self.update % self.cfg.log_every == 0:
            parts = " ".join(f"{j}={b.loss:.3f}" for j, b in stats.branches.items())
            log.info("step %d/%d  %.0f steps/s  return %.2f  SR %.3f  SPL %.3f  (last %d eps)  loss %.3f [%s]  "
                     "kl %.4f", self.step, self.cfg.steps, sps, row["r_mean"], row["success"], row["spl"], row["episodes"],
                     stats.loss, parts, stats.branches["agent"].approx_kl if "agent" in stats.branches else float("nan"))
        return row


def final_evaluation(trainer: LocalTrainer, episodes: int) -> dict:
    """Clean, (PVC)_random-attacked and (for attacker variants) own-attacker evaluation, plus the random baseline."""
    cfg, dev = trainer.cfg, trainer.device
    clean = dataclasses.replace(cfg.env, num_attackers=0)
    attacked = dataclasses.replace(cfg.env, num_attackers=cfg.num_attackers, attacker=AttackerConfig())
    settings: dict[str, tuple[EnvConfig, AttackerPolicy | None]] = {"clean": (clean, None),
                                                                    "attacked_random": (attacked, None)}
    if trainer.attacker is not None:
        settings["attacked_own"] = (trainer.env_cfg, trainer.attacker)
    out: dict[str, dict] = {}
    for name, (env_cfg, att) in settings.items():
        out[name] = evaluate(trainer.data, cfg.eval_split, env_cfg, trainer.agent, att, episodes, cfg.num_envs,
                             cfg.seed + 1, dev, cfg.eval_deterministic)
        out["random_" + name] = evaluate(trainer.data, cfg.eval_split, env_cfg, None, att, episodes, cfg.num_envs,
                                         cfg.seed + 1, dev)
    return out


