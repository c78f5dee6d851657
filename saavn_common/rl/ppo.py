"""The joint PPO objective of the paper (Sec. 3.3, Eq. loss) and the update step (Algorithm 1, appendix G).

Symbols follow the paper: branch j ∈ {ω (agent), (ν,pos), (ν,vol), (ν,cat)};
L^j = c_v·½·(V̂_θ^j(s) − V^j(s))² − [Â^j·log π_θ^j(a|s) + β·H(π_θ^j)], with PPO's clipped surrogate in place of
Â·log π and PPO's clipped value error; c_v = value_coef 0.5 and ½ = value_half as in SoundSpaces' ppo.py (the
paper's "0.5·(V̂−V)²" is that product's 0.5·½ = 0.25 in SoundSpaces; value_half 1.0 gives the literal 0.5); L^ν = (L^{ν,cat} + L^{ν,vol} + L^{ν,pos}) / 3;
L = w1·L^{ν,cat} + w2·L^{ν,vol} + w3·L^{ν,pos} + w4·L^ω.
Advantages Â^j by GAE (Schulman et al. 2016), one call per branch: the agent on r, every attacker head on −r
(zero-sum game, Sec. 3.1: R^ω = r, R^ν = −r), each with its own critic's values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Literal

import torch
from torch import Tensor, nn
from torch.distributions import Categorical

from .config import PPOConfig
from .networks import HEADS, audio_live
from .trajectory import Batch
from .update_stats import UpdateStats

BRANCHES = ("agent", "pos", "vol", "cat")


def gae(rewards: Tensor, values: Tensor, dones: Tensor, bootstrap: Tensor, gamma: float, lam: float,
        rho: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Advantages Â_t and returns Â_t + V_t.

    rewards (T, B, ...) — reward received after the action at step t;
    values (T, B, ...) — V(s_t) under the behaviour policy;
    dones (T, B) — the episode ended after step t (no bootstrap across it); broadcast over trailing axes;
    bootstrap (B, ...) — V(s_T), the value of the observation following the last step;
    rho (T, B, ...) — truncated importance weights min(1, π/μ) of off-policy steps (rl/offpolicy.py), or None.

    δ_t = r_t + γ·(1−done_t)·V_{t+1} − V_t;  Â_t = δ_t + γλ·(1−done_t)·Â_{t+1}.
    With ρ (V-trace, Espeholt et al. 2018, c_t = λ·ρ_t): Â_t = ρ_t·δ_t + γλ·ρ_t·(1−done_t)·Â_{t+1}, so that
    Â_t + V_t is the V-trace target v_t; at ρ ≡ 1 it is GAE.
    """
    T = rewards.shape[0]
    nonterminal = 1.0 - dones.to(values.dtype)
    while nonterminal.dim() < values.dim():
        nonterminal = nonterminal.unsqueeze(-1)
    adv = torch.zeros_like(values)
    last = torch.zeros_like(bootstrap, dtype=values.dtype)
    for t in reversed(range(T)):
        next_value = bootstrap if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * nonterminal[t] * next_value - values[t]
        last = delta + gamma * lam * nonterminal[t] * last
        if rho is not None:
            last = rho[t] * last
        adv[t] = last
    return adv, adv + values


def total_attacker_value(batch: Batch, values: Tensor, cfg: PPOConfig) -> Tensor:
    """V^ν = Σ_k w_k V^k / Σ_k w_k over the learned heads k of each attacker: (..., N, 3) → (..., N)."""
    assert batch.attacker_learned is not None
    w = torch.tensor([cfg.w_pos, cfg.w_vol, cfg.w_cat], dtype=values.dtype, device=values.device)
    w = w * batch.attacker_learned.to(values.device, values.dtype)
    return (values * w).sum(-1) / w.sum(-1).clamp_min(1e-12)


def _joint_rho(batch: Batch, rho: Tensor) -> Tensor:
    """The joint (pos, vol, cat) action's weight of each attacker: the product of its learned heads' truncated
    weights, (..., N, 3) → (..., N); never above min(1, Π_k π^k/μ^k), the joint action's own truncated ratio."""
    assert batch.attacker_learned is not None
    learned = batch.attacker_learned.to(rho.device)
    return torch.where(learned, rho, torch.ones_like(rho)).prod(-1)


def with_advantages(batch: Batch, cfg: PPOConfig) -> Batch:
    """GAE(γ, τ) per branch: agent on r with V^ω; each attacker head on −r with its own critic V^j
    (or, with ``cfg.attacker_advantage == 'total'``, with the attacker's total critic V^ν)."""
    b = batch
    adv, ret = gae(b.rewards.float(), b.agent_value.float(), b.dones, b.agent_bootstrap.float(), cfg.gamma,
                   cfg.gae_lambda, rho=b.agent_rho)
    out = dataclasses.replace(b, agent_adv=adv, agent_ret=ret)
    if b.attacker_value is not None and b.attacker_learned is not None:
        values, boot = b.attacker_value.float(), b.attacker_bootstrap.float()
        neg_r = (-b.rewards.float())[:, :, None, None].expand_as(values)  # zero-sum: R^ν = −r
        rho = b.attacker_rho
        a_adv, a_ret = gae(neg_r, values, b.dones, boot, cfg.gamma, cfg.gae_lambda, rho=rho)
        if cfg.attacker_advantage == "total":
            tv, tb = total_attacker_value(b, values, cfg), total_attacker_value(b, boot, cfg)
            t_rho = None if rho is None else _joint_rho(b, rho)
            t_adv, _ = gae(neg_r[..., 0], tv, b.dones, tb, cfg.gamma, cfg.gae_lambda, rho=t_rho)
            a_adv = t_adv.unsqueeze(-1).expand_as(values).contiguous()
        out = dataclasses.replace(out, attacker_adv=a_adv, attacker_ret=a_ret)
    return out


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def _normalize(adv: Tensor, mask: Tensor | None) -> Tensor:
    mean = _masked_mean(adv, mask)
    var = _masked_mean((adv - mean) ** 2, mask)
    return (adv - mean) / (var.sqrt() + 1e-5)


@dataclass
class BranchTerms:
    """The pieces of one branch's L^j (scalars) plus diagnostics."""

    policy: Tensor     # −E[min(ρ·Â^j, clip(ρ, 1−ε, 1+ε)·Â^j)]
    value: Tensor      # E[max((V−R)², (V_old + clip(V−V_old, ±ε) − R)²)]
    entropy: Tensor    # E[H(π_θ^j)]
    approx_kl: Tensor  # E[(ρ − 1) − log ρ]
    clipfrac: Tensor   # E[|ρ − 1| > ε]

    def loss(self, cfg: PPOConfig) -> Tensor:
        """L^j = policy term + c_v·½·value error − β·H (c_v = value_coef, ½ = value_half, β = entropy_coef)."""
        return self.policy + cfg.value_coef * cfg.value_half * self.value - cfg.entropy_coef * self.entropy


def branch_terms(logits: Tensor, actions: Tensor, old_logp: Tensor, adv: Tensor, values: Tensor,
                 old_values: Tensor, returns: Tensor, cfg: PPOConfig, mask: Tensor | None = None) -> BranchTerms:
    """Clipped policy loss with Â^j, clipped value loss and entropy for one branch; ``mask`` selects the entries
    (e.g. learned (attacker, head) pairs) that count."""
    dist = Categorical(logits=logits)
    logp = dist.log_prob(actions)
    entropy = dist.entropy()
    if cfg.normalize_advantage:
        adv = _normalize(adv, mask)
    log_ratio = logp - old_logp
    ratio = log_ratio.exp()                                                     # ρ = π_θ(a|s) / π_old(a|s)
    surr1 = ratio * adv
    surr2 = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * adv
    policy = -_masked_mean(torch.min(surr1, surr2), mask)                      # −Â^j·log π term (PPO-clip)
    if cfg.clip_value_loss:
        v_clipped = old_values + (values - old_values).clamp(-cfg.clip, cfg.clip)
        v_err = torch.max((values - returns) ** 2, (v_clipped - returns) ** 2)  # (V̂_θ^j − V^j)², clipped
    else:
        v_err = (values - returns) ** 2
    value = _masked_mean(v_err, mask)
    with torch.no_grad():
        approx_kl = _masked_mean((ratio - 1.0) - log_ratio, mask)
        clipfrac = _masked_mean(((ratio - 1.0).abs() > cfg.clip).float(), mask)
    return BranchTerms(policy, value, _masked_mean(entropy, mask), approx_kl, clipfrac)


def learned_branches(batch: Batch, train_agent: bool = True) -> dict[str, bool]:
    """Which of agent/pos/vol/cat have a loss in this batch (fix/random heads are masked out)."""
    out = {"agent": train_agent, "pos": False, "vol": False, "cat": False}
    if batch.has_attacker:
        assert batch.attacker_learned is not None
        for i, h in enumerate(HEADS):
            out[h] = bool(batch.attacker_learned[:, i].any())
    return out


def joint_loss(agent: nn.Module, attacker: nn.Module | None, mb: Batch, cfg: PPOConfig,
               branches: dict[str, bool], sa_regularizer: Callable[[nn.Module, Batch], Tensor] | None = None,
               weights: dict[str, float] | None = None) -> tuple[Tensor, dict[str, float]]:
    """Eq. (loss) on one minibatch; returns L and a stats dict (per-branch pieces, KL, clip fraction, entropy)."""
    assert mb.agent_adv is not None, "call with_advantages(batch, cfg) first"
    w = dict(weights if weights is not None else cfg.branch_weights())
    active = [j for j in BRANCHES if branches.get(j)]
    if not active:
        raise ValueError("no branch is learned")
    if cfg.normalize_branch_weights:
        total_w = sum(w[j] for j in active)
        w = {j: (w[j] / total_w if total_w > 0 else 0.0) for j in BRANCHES}
    stats: dict[str, float] = {}
    losses: dict[str, Tensor] = {}

    def record(j: str, terms: BranchTerms, lj: Tensor) -> None:
        stats.update({f"{j}/policy_loss": float(terms.policy.detach()), f"{j}/value_loss": float(terms.value.detach()),
                      f"{j}/entropy": float(terms.entropy.detach()), f"{j}/approx_kl": float(terms.approx_kl),
                      f"{j}/clipfrac": float(terms.clipfrac), f"{j}/loss": float(lj.detach())})

    if branches.get("agent"):
        # ω branch: π^ω_θ(a^ω_t | s^1_t, h^1_{t−1}), V^ω_θ; Â^ω from r
        logits, values, _ = agent(mb.obs, mb.agent_hidden0, mb.masks)
        terms = branch_terms(logits, mb.agent_action, mb.agent_logp, mb.agent_adv, values, mb.agent_value,
                             mb.agent_ret, cfg)
        l_agent = terms.loss(cfg)
        if sa_regularizer is not None:
            reg = sa_regularizer(agent, mb)                     # κ·KL(π(·|s) ‖ π(·|s+δ)) (SA-PPO)
            stats["agent/sa_kl"] = float(reg.detach())
            l_agent = l_agent + cfg.sa_reg_coef * reg
        losses["agent"] = l_agent
        record("agent", terms, l_agent)

    if attacker is not None and any(branches.get(h) for h in HEADS):
        assert mb.attacker_learned is not None and mb.attacker_adv is not None
        # ν branches: π^{ν,k}_θ(a^{ν,k}_t | s^2_t, h^2_{t−1}) and V^{ν,k}_θ for k ∈ {pos, vol, cat}; Â^{ν,k} from −r
        logits, values, _ = attacker(mb.obs, mb.attacker_hidden0, mb.masks, mb.attacker_prev_action)
        T, B = mb.T, mb.B
        for i, h in enumerate(HEADS):
            if not branches.get(h):
                continue                                        # fix/random head: no loss, no gradient
            mask = mb.attacker_learned[:, i].to(values.device).view(1, 1, -1).expand(T, B, -1)
            terms = branch_terms(logits[h], mb.attacker_action[..., i], mb.attacker_logp[..., i],
                                 mb.attacker_adv[..., i], values[..., i], mb.attacker_value[..., i],
                                 mb.attacker_ret[..., i], cfg, mask)
            losses[h] = terms.loss(cfg)
            record(h, terms, losses[h])
        with torch.no_grad():
            tv = total_attacker_value(mb, values, cfg)               # attacker total critic V^ν
            stats["attacker/total_value"] = float(tv.mean())
        learned_att = [losses[h] for h in HEADS if h in losses]
        stats["attacker/loss"] = float(sum(learned_att).detach() / 3.0)      # L^ν = (L^cat + L^vol + L^pos) / 3 (report)

    # L = w1·L^{ν,cat} + w2·L^{ν,vol} + w3·L^{ν,pos} + w4·L^ω
    total = sum(w[j] * losses[j] for j in losses)
    stats["loss"] = float(total.detach())
    return total, stats  # type: ignore[return-value]


def _params(*modules: nn.Module | None) -> list[nn.Parameter]:
    return [p for m in modules if m is not None for p in m.parameters() if p.requires_grad]


class PPOLearner:
    """Optimiser state + the update step shared by the local trainer, CartPole and the distributed learner.

    ``mode='joint'`` (SAAVN, Algorithm 1): one Adam over θ^ω and θ^ν, one loss L, one gradient clip.
    ``mode='idl'`` (independent learning): one Adam per side; updates alternate between the agent (L^ω only) and
    the attacker (its learned ν branches only) every ``cfg.idl_period`` updates.
    """

    def __init__(self, agent: nn.Module, attacker: nn.Module | None, cfg: PPOConfig,
                 mode: Literal["joint", "idl"] = "joint", train_agent: bool = True,
                 sa_regularizer: Callable[[nn.Module, Batch], Tensor] | None = None, seed: int = 0,
                 total_updates: int | None = None) -> None:
        self.agent, self.attacker, self.cfg, self.mode = agent, attacker, cfg, mode
        self.train_agent = train_agent
        self.sa_regularizer = sa_regularizer if cfg.sa_reg_coef > 0 else None
        self.num_updates = 0
        self.total_updates = total_updates
        self.generator = torch.Generator().manual_seed(seed)
        if mode == "joint":
            self.optimizers = {"joint": torch.optim.Adam(_params(agent if train_agent else None, attacker),
                                                         lr=cfg.lr, eps=cfg.adam_eps)}
        elif mode == "idl":
            self.optimizers = {"agent": torch.optim.Adam(_params(agent), lr=cfg.lr, eps=cfg.adam_eps)}
            if attacker is not None:
                self.optimizers["attacker"] = torch.optim.Adam(_params(attacker), lr=cfg.lr, eps=cfg.adam_eps)
        else:
            raise ValueError(f"unknown learner mode {mode!r}")

    def _lr(self) -> float:
        if self.cfg.lr_anneal and self.total_updates:
            return self.cfg.lr * max(0.0, 1.0 - self.num_updates / self.total_updates)
        return self.cfg.lr

    def _phase(self, branches: dict[str, bool]) -> tuple[str, dict[str, bool], list[nn.Parameter]]:
        if self.mode == "joint":
            return "joint", branches, _params(self.agent if branches["agent"] else None,
                                              self.attacker if any(branches[h] for h in HEADS) else None)
        attacker_learns = self.attacker is not None and any(branches[h] for h in HEADS)
        side = "agent" if (self.num_updates // self.cfg.idl_period) % 2 == 0 or not attacker_learns else "attacker"
        if side == "agent":
            return "agent", {**branches, "pos": False, "vol": False, "cat": False}, _params(self.agent)
        return "attacker", {**branches, "agent": False}, _params(self.attacker)

    def update(self, batch: Batch) -> UpdateStats:
        """PPO epochs × minibatches on one rollout; returns the mean of each stat over the optimisation steps."""
        cfg = self.cfg
        if batch.agent_adv is None:
            batch = with_advantages(batch, cfg)
        branches = learned_branches(batch, self.train_agent)
        opt_name, branches, params = self._phase(branches)
        opt = self.optimizers[opt_name]
        lr = self._lr()
        for group in opt.param_groups:
            group["lr"] = lr
        recurrent = bool(getattr(self.agent, "is_recurrent", True))
        sums: dict[str, float] = {}
        n = 0
        for _ in range(cfg.epochs):
            for mb in batch.minibatches(cfg.num_minibatches, recurrent, self.generator):
                loss, stats = joint_loss(self.agent, self.attacker, mb, cfg, branches, self.sa_regularizer)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                stats["grad_norm"] = float(nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
                opt.step()
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                n += 1
        self.num_updates += 1
        return UpdateStats.from_means({k: v / n for k, v in sums.items()}, lr=lr, side=opt_name,
                                      audio_live=audio_live(self.agent, batch.obs))

    def state_dict(self) -> dict:
        return {"optimizers": {k: o.state_dict() for k, o in self.optimizers.items()}, "num_updates": self.num_updates,
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        self.num_updates = int(state["num_updates"])
        self.generator.set_state(state["generator"])
