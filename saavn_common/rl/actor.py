"""The acting half of a trainer: networks built for a vector env, one-step action selection, and the step loop
that fills a RolloutStorage.

Shared by the single-process trainer (``train_local.LocalTrainer``) and the distributed sim worker, so both sample
exactly the same way (same RNG consumption, same masks / hidden-state / previous-action bookkeeping).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Categorical

from .config import ModelConfig, PPOConfig
from .networks import HEADS, AgentNet, AttackerPolicy
from .sa_mdp import perturb_step
from .trajectory import RolloutStorage


def _step(obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.unsqueeze(0) for k, v in obs.items()}


@torch.no_grad()
def act_agent(agent: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor,
              deterministic: bool = False) -> dict[str, Tensor]:
    """obs (B, ...), hidden (B, H), masks (B,) → action (B,), logp (B,), value (B,), hidden (B, H), logits (B, A)."""
    logits, value, h = agent(_step(obs), hidden, masks.unsqueeze(0))
    logits, value = logits[0], value[0]
    dist = Categorical(logits=logits)
    action = logits.argmax(-1) if deterministic else dist.sample()
    return {"action": action, "logp": dist.log_prob(action), "value": value, "hidden": h, "logits": logits}


@torch.no_grad()
def agent_value(agent: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor) -> Tensor:
    """V(s) for bootstrapping the last step of a rollout."""
    _, value, _ = agent(_step(obs), hidden, masks.unsqueeze(0))
    return value[0]


@torch.no_grad()
def act_attacker(attacker: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor,
                 prev_action: Tensor, deterministic: bool = False) -> dict[str, Tensor]:
    """obs (B, ...), hidden (B, N, H), masks (B,), prev_action (B, N, 3) → action/logp/value (B, N, 3), hidden."""
    logits, values, h = attacker(_step(obs), hidden, masks.unsqueeze(0), prev_action.unsqueeze(0))
    actions, logps = [], []
    for k in HEADS:
        lg = logits[k][0]
        dist = Categorical(logits=lg)
        a = lg.argmax(-1) if deterministic else dist.sample()
        actions.append(a)
        logps.append(dist.log_prob(a))
    return {"action": torch.stack(actions, -1), "logp": torch.stack(logps, -1), "value": values[0], "hidden": h}


def tensors(obs: dict[str, np.ndarray], device: torch.device) -> dict[str, Tensor]:
    return {k: torch.from_numpy(v).to(device) for k, v in obs.items()}


@dataclass
class Models:
    agent: AgentNet
    attacker: AttackerPolicy | None
    learned: Tensor | None
    """(N, 3) bool: which (attacker, head) pairs are learned (None without attackers)."""


def build_models(venv, model_cfg: ModelConfig, device: torch.device) -> Models:
    """The agent and (when the env has attackers) the attacker networks for this env's spaces."""
    agent = AgentNet(venv.obs_spec, model_cfg).to(device)
    attacker, learned = None, None
    if venv.num_attackers:
        attacker = AttackerPolicy(venv.obs_spec, model_cfg, venv.head_sizes, venv.num_attackers).to(device)
        attacker.set_category_mask(venv.cat_allowed)
        learned = torch.tensor([[h in lh for h in HEADS] for lh in venv.learned_heads], dtype=torch.bool)
    return Models(agent, attacker, learned)


class RolloutActor:
    """Steps ``venv`` with the current networks, carrying the recurrent state across rollouts.

    ``sa`` = (PPOConfig, generator) turns on the SA-MDP perturbation of the agent's spectrogram (the agent acts on,
    and the storage records, s + δ).
    """

    def __init__(self, venv, agent: AgentNet | None, attacker: AttackerPolicy | None, device: torch.device,
                 sa: tuple[PPOConfig, torch.Generator] | None = None) -> None:
        self.venv, self.agent, self.attacker, self.device, self.sa = venv, agent, attacker, device, sa
        self.B = venv.num_envs
        self.N = venv.num_attackers if attacker is not None else 0

    def restart(self, seed: int | None = None) -> None:
        """(Re-seed and) reset every env: fresh episodes, zero recurrent state, no previous attacker action."""
        if seed is not None:
            self.venv.seed(seed)
        self.obs = tensors(self.venv.reset(), self.device)
        self.masks = torch.zeros(self.B, device=self.device)
        self.hidden = self.agent.initial_hidden(self.B, self.device) if self.agent is not None else None
        self.a_hidden: Tensor | None = None
        if self.attacker is not None:
            self.a_hidden = self.attacker.initial_hidden(self.B, self.device)
            self.prev_action = torch.full((self.B, self.N, 3), -1, dtype=torch.long, device=self.device)

    def state_dict(self) -> dict:
        """The env state plus what the actor carries between steps (last observation, masks, recurrent states,
        previous attacker action): with it a resumed run continues mid-episode, bit for bit."""
        st = {"env": self.venv.state_dict(), "obs": {k: v.cpu() for k, v in self.obs.items()},
              "masks": self.masks.cpu(), "hidden": self.hidden.cpu()}
        if self.attacker is not None:
            st.update(a_hidden=self.a_hidden.cpu(), prev_action=self.prev_action.cpu())
        return st

    def load_state_dict(self, st: dict) -> None:
        self.venv.load_state_dict(st["env"])
        self.obs = {k: v.to(self.device) for k, v in st["obs"].items()}
        self.masks, self.hidden = st["masks"].to(self.device), st["hidden"].to(self.device)
        self.a_hidden = None
        if self.attacker is not None:
            self.a_hidden, self.prev_action = st["a_hidden"].to(self.device), st["prev_action"].to(self.device)

    def step(self, deterministic: bool = False, random_policy=None) -> dict:
        """Act on the current observation, step the env, carry the state over → what the step consumed and gave:
        obs / masks (before the step), agent and attacker outputs, reward, done, info. ``random_policy`` (with
        ``agent=None``) plays the random baseline instead of the agent network."""
        obs, masks = self.obs, self.masks
        if self.sa is not None:  # SA-MDP: the agent acts on (and learns from) s + δ^adv; vision untouched
            obs = perturb_step(self.agent, obs, self.hidden, masks, self.sa[0], self.sa[1])
        out = None
        if random_policy is not None:
            action = random_policy.act(self.venv.on_goal())
        else:
            out = act_agent(self.agent, obs, self.hidden, masks, deterministic)
            action = out["action"].cpu().numpy()
        a_out = None
        if self.attacker is not None:
            a_out = act_attacker(self.attacker, obs, self.a_hidden, masks, self.prev_action, deterministic)
        nobs, reward, done, info = self.venv.step(action, a_out["action"].cpu().numpy() if a_out is not None else None)
        done_t = torch.from_numpy(done).to(self.device)
        att = None
        if a_out is not None:
            applied = torch.from_numpy(info["attacker_taken"]).to(self.device)  # in the heads' action spaces
            att = {"action": applied, "prev_action": self.prev_action, "logp": a_out["logp"], "value": a_out["value"]}
            self.prev_action = torch.where(done_t[:, None, None], torch.full_like(applied, -1), applied)
            self.a_hidden = a_out["hidden"]
        if out is not None:
            self.hidden = out["hidden"]
        self.masks = (~done_t).float()
        self.obs = tensors(nobs, self.device)
        return {"obs": obs, "masks": masks, "agent": out, "attacker": att, "action": action, "reward": reward,
                "done": done, "done_t": done_t, "info": info}

    def rollout(self, storage: RolloutStorage) -> list[dict]:
        """Fill ``storage`` with its T steps, the observation after them and its bootstrap values V(s_T); returns
        the metric dicts of the episodes that finished."""
        storage.reset(self.hidden, self.a_hidden)
        episodes: list[dict] = []
        for _ in range(storage.T):
            s = self.step()
            storage.insert(s["obs"], s["masks"], s["agent"], s["reward"], s["done"], s["attacker"])
            episodes.extend(s["info"]["episodes"])
        storage.finish(self.obs, *self.bootstrap())
        return episodes

    def bootstrap(self) -> tuple[Tensor, Tensor | None]:
        """V(s_T) of the observation after the last step: agent (B,), attacker per head (B, N, 3) or None."""
        boot = agent_value(self.agent, self.obs, self.hidden, self.masks)
        a_boot = None
        if self.attacker is not None:
            a_boot = act_attacker(self.attacker, self.obs, self.a_hidden, self.masks, self.prev_action)["value"]
        return boot, a_boot
