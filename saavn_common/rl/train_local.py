"""Single-process SAAVN trainer: VectorEnv + networks + joint PPO update in one process (debugging, small runs).

Run directory layout::

    RUN_DIR/config.json        the resolved TrainConfig
    RUN_DIR/checkpoint.pt      model + optimiser + RNG + counters + curve (atomic; written every ckpt_every updates)
    RUN_DIR/curve.json         learning curve rows (atomic)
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from ..atomic import atomic_open, atomic_write_text
from ..config import to_dict
from ..env.config import AttackerConfig, EnvConfig
from ..env.metrics import aggregate
from ..errors import ConfigError, UserError
from .acting import act_agent, act_attacker
from .actor import RolloutActor, build_models, tensors as _tensors
from .checkpoint import load_model_state, model_state, read_checkpoint, rng_state, set_rng_state, write_checkpoint
from .config import ModelConfig, PPOConfig
from .networks import HEADS, AgentNet, AttackerPolicy
from .ppo import PPOLearner
from .sa_mdp import make_regularizer
from .storage import RolloutStorage
from .variants import Variant, parse_variant

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """One local training run."""

    variant: str = "avn"
    """training variant (random, avn, saavn:P|V|C|PVC[,V=0.1,C=person6], idl[:X], sa-mdp)."""
    steps: int = 100_000
    """environment steps (summed over the vector env) to train for."""
    num_envs: int = 4
    """parallel environments in the vector env (B)."""
    num_attackers: int = 1
    """attackers in the training env for the saavn/idl variants."""
    seed: int = 0
    """seed of torch, numpy, python and the environments."""
    dataset: str = "mp3d"
    """dataset folder of the data root (the tiny preset generates mp3d)."""
    train_split: str = "train_telephone"
    """episodes used for training."""
    eval_split: str = "test_telephone"
    """episodes used for the final evaluation."""
    eval_episodes: int = 100
    """episodes per final evaluation setting (a smaller split is cycled: repeated passes of the stochastic policy)."""
    eval_deterministic: bool = False
    """evaluate with argmax actions instead of sampling (SoundSpaces evaluates by sampling)."""
    ckpt_every: int = 20
    """updates between checkpoints (and environment re-seeds, see the module docstring)."""
    log_every: int = 1
    """updates between progress lines."""
    window: int = 50
    """episodes in the running means of the progress display (appendix G 'reward window size' 50)."""
    device: str = "auto"
    """torch device: auto (CUDA when present), cpu, cuda, cuda:N."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """network sizes (see ModelConfig)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """the joint PPO update (see PPOConfig)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """environment rewards/sensors (the variant sets the attacker part)."""

    _ranges: ClassVar[dict[str, tuple]] = {"steps": (1, None), "num_envs": (1, 1024), "num_attackers": (1, 16),
                                           "eval_episodes": (0, None), "ckpt_every": (1, None), "log_every": (1, None),
                                           "window": (1, None)}

    def validate(self) -> None:
        parse_variant(self.variant)


PRESETS: dict[str, dict] = {
    # tiny: small nets and short rollouts so a run fits in minutes on 2 CPU cores. lr 2e-3: at 1e-3 AVN reached
    # SR 1.0 but SPL only 0.67 on the test split after 300 k steps (seed 0); 2e-3 sharpens the paths in budget
    # (docs/results.md, bench/learning.py).
    "tiny": {"model": dataclasses.asdict(ModelConfig.preset("small")), "num_envs": 8,
             "ppo": {"num_steps": 64, "lr": 2e-3, "num_minibatches": 2}},
    "paper": {},
}


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {name}: CUDA is not available on this machine")
    try:
        return torch.device(name)
    except RuntimeError:
        raise UserError(f"--device {name!r} is not a torch device") from None


class LocalTrainer:
    """Owns the env, the nets, the learner and the counters of one run; ``run()`` trains until ``cfg.steps``."""

    def __init__(self, data, cfg: TrainConfig, out: Path, threads: int | None = None) -> None:
        from ..env.vector import VectorEnv

        self.cfg, self.out, self.data = cfg, Path(out), data
        self.variant: Variant = parse_variant(cfg.variant)
        if not self.variant.trains:
            raise ConfigError("variant 'random' has nothing to train; use it with `saavn train --local --eval-only`")
        torch.set_num_threads(threads or cfg.ppo.threads)
        self.device = resolve_device(cfg.device)
        self._seed_all(cfg.seed)
        self.env_cfg = self.variant.env_config(cfg.env, cfg.num_attackers)
        self.venv = VectorEnv(data, cfg.train_split, cfg.num_envs, self.env_cfg, seed=cfg.seed)
        models = build_models(self.venv, cfg.model, self.device)
        self.agent, self.attacker = models.agent, models.attacker
        self.N = self.venv.num_attackers
        if self.attacker is not None:
            self.learned = models.learned
        ppo = cfg.ppo
        self.sa = self.variant.kind == "sa-mdp"
        total_updates = max(1, cfg.steps // (ppo.num_steps * cfg.num_envs))
        self.learner = PPOLearner(self.agent, self.attacker, ppo, mode=self.variant.learner_mode,
                                  sa_regularizer=make_regularizer(ppo) if self.sa else None, seed=cfg.seed,
                                  total_updates=total_updates)
        self.total_updates = total_updates
        self.storage = RolloutStorage(ppo.num_steps, cfg.num_envs, self.venv.obs_spec, cfg.model.hidden_size,
                                      self.N, cfg.model.hidden_size, self.device)
        self.step = 0
        self.update = 0
        self.curve: list[dict] = []
        self.episodes: deque[dict] = deque(maxlen=cfg.window)
        self.sa_gen = torch.Generator().manual_seed(cfg.seed + 7)
        self.actor = RolloutActor(self.venv, self.agent, self.attacker, self.device,
                                  sa=(ppo, self.sa_gen) if self.sa else None)

    # --- state ------------------------------------------------------------------------------------------------
    @staticmethod
    def _seed_all(seed: int) -> None:
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)

    def state_dict(self) -> dict:
        rng = rng_state()
        rng["sa"] = self.sa_gen.get_state()
        return {**model_state(self.agent, self.attacker, self.learner), "step": self.step, "update": self.update,
                "curve": self.curve, "episodes": list(self.episodes), "rng": rng, "config": to_dict(self.cfg),
                "actor": self.actor.state_dict()}

    def save(self) -> None:
        write_checkpoint(self.out / "checkpoint.pt", self.state_dict())
        atomic_write_text(self.out / "curve.json", json.dumps(self.curve))
        plot_curve(self.curve, self.out / "learning_curve.png", self.cfg.variant)

    def load(self, path: Path) -> None:
        st = read_checkpoint(path, self.device)
        load_model_state(st, self.agent, self.attacker, self.learner)
        self.step, self.update = int(st["step"]), int(st["update"])
        self.curve = list(st["curve"])
        self.episodes = deque(st["episodes"], maxlen=self.cfg.window)
        set_rng_state(st["rng"])
        self.sa_gen.set_state(st["rng"]["sa"])
        if "actor" not in st:
            raise UserError(f"{path} predates exact resume (no environment state); start a new run")
        self.actor.load_state_dict(st["actor"])

    # --- rollout + update -------------------------------------------------------------------------------------
    def _rollout(self) -> None:
        self.episodes.extend(self.actor.rollout(self.storage))
        self.step += self.cfg.ppo.num_steps * self.cfg.num_envs

    def _bootstrap(self):
        return self.actor.bootstrap()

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
        atomic_write_text(self.out / "config.json", json.dumps(to_dict(self.cfg), indent=1))
        t0, s0 = time.time(), self.step
        while self.step < self.cfg.steps:
            self._rollout()
            boot, a_boot = self._bootstrap()
            batch = self.storage.batch(boot, a_boot, self.learned if self.attacker is not None else None)
            stats = self.learner.update(batch)
            self.update += 1
            row = self._progress(stats, (self.step - s0) / max(time.time() - t0, 1e-9))
            self.curve.append(row)
            if self.update % self.cfg.ckpt_every == 0 or self.step >= self.cfg.steps:
                self.save()
        return self.curve[-1] if self.curve else {}

    def _progress(self, stats: dict, sps: float) -> dict:
        eps = list(self.episodes)
        mean = lambda k: float(np.mean([e[k] for e in eps])) if eps else float("nan")  # noqa: E731
        row = {"step": self.step, "update": self.update, "steps_per_s": sps, "return": mean("reward"),
               "success": mean("success"), "spl": mean("spl"), "episodes": len(eps),
               **{k: v for k, v in stats.items() if k.endswith("loss") or k.endswith("entropy")
                  or k.endswith("approx_kl") or k.endswith("clipfrac")}}
        if self.update % self.cfg.log_every == 0:
            parts = " ".join(f"{j}={stats[f'{j}/loss']:.3f}" for j in ("agent", *HEADS) if f"{j}/loss" in stats)
            log.info("step %d/%d  %.0f steps/s  return %.2f  SR %.3f  SPL %.3f  (last %d eps)  loss %.3f [%s]  "
                     "kl %.4f", self.step, self.cfg.steps, sps, row["return"], row["success"], row["spl"], len(eps),
                     stats["loss"], parts, stats.get("agent/approx_kl", float("nan")))
        return row


def plot_curve(curve: list[dict], path: Path, title: str) -> None:
    """Return, SR and SPL (running means over the last episodes) against steps; written atomically."""
    if not curve:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in curve]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.plot(steps, [r["return"] for r in curve])
    a1.set_xlabel("steps")
    a1.set_ylabel("episode return (running mean)")
    a2.plot(steps, [r["success"] for r in curve], label="SR")
    a2.plot(steps, [r["spl"] for r in curve], label="SPL")
    a2.set_xlabel("steps")
    a2.set_ylim(0, 1)
    a2.legend()
    fig.suptitle(f"saavn train --local: {title}")
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    plt.close(fig)


# --- evaluation ---------------------------------------------------------------------------------------------------
def evaluate(data, split: str, env_cfg: EnvConfig, agent: AgentNet | None, attacker: AttackerPolicy | None,
             episodes: int, num_envs: int, seed: int, device: torch.device, deterministic: bool = False,
             observer=None) -> dict:
    """Run ``episodes`` episodes of ``split`` (sequential order, cycled if the split is smaller) → aggregated metrics.

    ``agent=None`` evaluates the random baseline (perfect stopping). ``attacker`` drives the learned heads of
    ``env_cfg.attacker`` (fix/random heads are played by the environment). ``observer`` (optional) sees the
    episodes as they are played, e.g. to record some of them: ``observer.reset(venv)`` once after the reset and
    ``observer.step(venv, action, reward, done, info)`` after every vector step (an exception it raises aborts).
    """
    from ..env.random_policy import RandomPolicy
    from ..env.vector import VectorEnv

    cfg = dataclasses.replace(env_cfg, episode_order="sequential")
    venv = VectorEnv(data, split, num_envs, cfg, seed=seed)
    n_total = episodes  # a split smaller than this is cycled (sequential order), like repeated evaluation runs
    K = venv.num_envs
    quota = [len(range(k, n_total, K)) for k in range(K)]
    got: list[list[dict]] = [[] for _ in range(K)]
    needs_attacker = bool(venv.num_attackers) and any(venv.learned_heads)
    if needs_attacker and attacker is None:
        raise ConfigError("evaluation env has learned attacker heads but no attacker network was given")
    obs = _tensors(venv.reset(), device)
    masks = torch.zeros(K, device=device)
    rnd = RandomPolicy(seed)
    hidden = agent.initial_hidden(K, device) if agent is not None else None
    if needs_attacker:
        attacker.set_category_mask(venv.cat_allowed)  # type: ignore[union-attr]
        a_hidden = attacker.initial_hidden(K, device)  # type: ignore[union-attr]
        prev = torch.full((K, venv.num_attackers, 3), -1, dtype=torch.long, device=device)
    if observer is not None:
        observer.reset(venv)
    while any(len(g) < q for g, q in zip(got, quota)):
        if agent is None:
            action = rnd.act(venv.on_goal())
        else:
            out = act_agent(agent, obs, hidden, masks, deterministic)
            hidden, action = out["hidden"], out["action"].cpu().numpy()
        a_act = None
        if needs_attacker:
            a_out = act_attacker(attacker, obs, a_hidden, masks, prev, deterministic)  # type: ignore[arg-type]
            a_hidden, a_act = a_out["hidden"], a_out["action"].cpu().numpy()
        nobs, reward, done, info = venv.step(action, a_act)
        if observer is not None:
            observer.step(venv, action, reward, done, info)
        for e in info["episodes"]:
            k = int(e["env"])
            if len(got[k]) < quota[k]:
                got[k].append(e)
        done_t = torch.from_numpy(done).to(device)
        if needs_attacker:
            applied = torch.from_numpy(info["attacker_applied"]).to(device)
            prev = torch.where(done_t[:, None, None], torch.full_like(applied, -1), applied)
        masks = (~done_t).float()
        obs = _tensors(nobs, device)
    venv.close()
    return aggregate([e for g in got for e in g])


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


def build_config(preset: str, variant: str, steps: int, overrides: list[str], seed: int, device: str,
                 num_envs: int | None, *, cls: type = TrainConfig, config_file: str | Path | None = None):
    """Preset ← variant/steps/seed/device/num_envs ← ``config_file`` (YAML/TOML/JSON) ← ``--set`` overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (known: {', '.join(PRESETS)})")
    from .. import config as cfgmod

    base = json.loads(json.dumps(PRESETS[preset]))
    base.update(variant=variant, steps=steps, seed=seed, device=device)
    if num_envs is not None:
        base["num_envs"] = num_envs
    return cfgmod.load(cls, config_file, overrides, base=base)
