"""One place that assembles a run's parts from its config: the training variant, its environment config, a vector
env, the networks for that env's spaces, and what is derived from them (the chunk layout, the joint PPO learner with
its SA-MDP regulariser, the rollout actor with its SA-MDP generator, the weights template and the one path that loads
received weights).

Every role builds through :meth:`RunParts.build` — the learner (a one-env probe: it needs the spaces, not episodes),
each sim worker (its K environments), the local trainer, the evaluator (a probe of its evaluation setting) and
``saavn eval`` — so a change to how a run is put together is made once, and the roles cannot disagree about the
networks' shapes or the SA-MDP seed. Constructors of the services only store what this returns.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from ..bus.wire import ChunkSpec, Weights, WireError
from ..env.config import EnvConfig
from .actor import RolloutActor, build_models
from .networks import AgentNet, AttackerPolicy, load_arrays, template
from .ppo import PPOLearner
from .sa_mdp import make_regularizer
from .trajectory import chunk_spec
from .variants import Variant, parse_variant

SA_SEED_OFFSET = 7
"""The SA-MDP perturbation generator is seeded ``seed + 7``: apart from the env and network streams, and the same
on every role that perturbs (local trainer, sim workers), so a local and a distributed run draw the same δ."""


@dataclass
class RunParts:
    """The built parts of one role of a run. ``venv`` is the role's own vector env (a probe for the learner and
    the evaluator: call :meth:`close_env` once the spaces have been read)."""

    cfg: object
    """the run's TrainConfig (local) or ClusterConfig (distributed)."""
    variant: Variant
    env_cfg: EnvConfig
    venv: object
    agent: AgentNet
    attacker: AttackerPolicy | None
    learned: torch.Tensor | None
    """(N, 3) bool: the learned (attacker, head) pairs; None without an attacker network."""
    device: torch.device

    @classmethod
    def build(cls, cfg, data, device: torch.device, *, num_envs: int = 1, split: str | None = None,
              seed: int | None = None, env_cfg: EnvConfig | None = None) -> "RunParts":
        """The variant's training env (or ``env_cfg``) on ``split`` (default: the training split) with
        ``num_envs`` environments seeded ``seed`` (default ``cfg.seed``), and the networks for its spaces."""
        from ..env.vector import VectorEnv

        variant = parse_variant(cfg.variant)
        env_cfg = env_cfg if env_cfg is not None else variant.env_config(cfg.env, cfg.num_attackers)
        venv = VectorEnv(data, split or cfg.train_split, num_envs, env_cfg, seed=cfg.seed if seed is None else seed)
        models = build_models(venv, cfg.model, device)
        return cls(cfg, variant, env_cfg, venv, models.agent, models.attacker, models.learned, device)

    @property
    def sa_mdp(self) -> bool:
        return self.variant.kind == "sa-mdp"

    def close_env(self) -> None:
        self.venv.close()

    # --- learning ---------------------------------------------------------------------------------------------------
    def chunk_spec(self, reward_bound: float | None = None) -> ChunkSpec:
        """The layout of this run's trajectory chunks (T = ``ppo.num_steps``), as workers send and the learner
        checks them."""
        v = self.venv
        kw = {} if reward_bound is None else {"reward_bound": reward_bound}
        return chunk_spec(v.obs_spec, v.head_sizes, v.num_attackers, self.cfg.ppo.num_steps,
                          self.cfg.model.hidden_size, **kw)

    def ppo_learner(self, total_updates: int) -> PPOLearner:
        """The joint (or IDL) PPO learner of the variant, with the SA-MDP regulariser when it is SA-MDP."""
        ppo = self.cfg.ppo
        return PPOLearner(self.agent, self.attacker, ppo, mode=self.variant.learner_mode,
                          sa_regularizer=make_regularizer(ppo) if self.sa_mdp else None, seed=self.cfg.seed,
                          total_updates=max(1, total_updates))

    def actor(self, venv=None, sa_seed: int | None = None) -> RolloutActor:
        """The rollout actor over ``venv`` (default: this role's env); SA-MDP perturbs with a generator seeded
        ``sa_seed + SA_SEED_OFFSET`` (default: the run's seed)."""
        sa = None
        if self.sa_mdp:
            base = self.cfg.seed if sa_seed is None else sa_seed
            sa = (self.cfg.ppo, torch.Generator().manual_seed(base + SA_SEED_OFFSET))
        return RolloutActor(self.venv if venv is None else venv, self.agent, self.attacker, self.device, sa=sa)

    # --- weights ----------------------------------------------------------------------------------------------------
    def nets(self) -> dict[str, torch.nn.Module]:
        """The networks that travel as weights, by wire name."""
        return {"agent": self.agent} | ({"attacker": self.attacker} if self.attacker is not None else {})

    @cached_property
    def weights_template(self) -> dict:
        """``wire.decode(..., template=)`` for this role's networks: names, shapes and dtypes of every entry
        (computed once: shapes do not change, and on CUDA reading them copies the parameters)."""
        return {name: template(net) for name, net in self.nets().items()}

    def load_weights(self, w: Weights) -> None:
        """Copy a received version into the networks. The one loading path of workers and evaluators: every net
        this role has must be in ``w`` with the same entries (WireError otherwise: another architecture)."""
        for name, net in self.nets().items():
            if name not in w.tensors:
                raise WireError("missing_field", f"the weights carry no {name!r} network")
            load_arrays(net, w.tensors[name])
