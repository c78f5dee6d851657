import dataclasses

import numpy as np
import torch

from saavn_common.rl.config import PPOConfig
from saavn_common.rl.networks import HEADS
from saavn_common.rl.ppo import PPOLearner, branch_terms, joint_loss, learned_branches, with_advantages

from rl_helpers import random_batch, small_nets


def _direct(logits, actions, old_logp, adv, values, old_values, returns, cfg):
    """Eq. (loss) pieces recomputed with numpy, independently of branch_terms."""
    lg = logits.detach().numpy().astype(np.float64)
    lg = lg - lg.max(-1, keepdims=True)
    logp_all = lg - np.log(np.exp(lg).sum(-1, keepdims=True))
    a = actions.numpy()
    logp = np.take_along_axis(logp_all, a[..., None], -1)[..., 0]
    ent = -(np.exp(logp_all) * logp_all).sum(-1)
    A = adv.numpy().astype(np.float64)
    A = (A - A.mean()) / (A.std() + 1e-5)
    rho = np.exp(logp - old_logp.numpy())
    pol = -np.minimum(rho * A, np.clip(rho, 1 - cfg.clip, 1 + cfg.clip) * A).mean()
    v, vo, R = values.detach().numpy(), old_values.numpy(), returns.numpy()
    vc = vo + np.clip(v - vo, -cfg.clip, cfg.clip)
    val = np.maximum((v - R) ** 2, (vc - R) ** 2).mean()
    return pol, val, ent.mean(), pol + cfg.value_coef * cfg.value_half * val - cfg.entropy_coef * ent.mean()


def test_branch_terms_match_direct_recomputation():
    g = torch.Generator().manual_seed(1)
    T, B, A = 7, 3, 4
    logits = torch.randn(T, B, A, generator=g)
    actions = torch.randint(0, A, (T, B), generator=g)
    old_logp = torch.log_softmax(logits + 0.3 * torch.randn(T, B, A, generator=g), -1).gather(-1, actions[..., None])[..., 0]
    adv, values = torch.randn(T, B, generator=g), torch.randn(T, B, generator=g)
    old_values, returns = values + 0.2 * torch.randn(T, B, generator=g), torch.randn(T, B, generator=g)
    cfg = PPOConfig()
    terms = branch_terms(logits, actions, old_logp, adv, values, old_values, returns, cfg)
    pol, val, ent, total = _direct(logits, actions, old_logp, adv, values, old_values, returns, cfg)
    assert np.isclose(float(terms.policy), pol, rtol=1e-4, atol=1e-6)
    assert np.isclose(float(terms.value), val, rtol=1e-4)
    assert np.isclose(float(terms.entropy), ent, rtol=1e-4)
    assert np.isclose(float(terms.loss(cfg)), total, rtol=1e-4, atol=1e-6)


def test_joint_loss_is_paper_weighted_sum_of_branches():
    agent, attacker = small_nets()
    cfg = dataclasses.replace(PPOConfig(), normalize_branch_weights=False)
    batch = with_advantages(random_batch(agent, attacker), cfg)
    total, stats = joint_loss(agent, attacker, batch, cfg, learned_branches(batch))
    # L = 1/6·L^cat + 1/6·L^vol + 1/6·L^pos + 1/2·L^agent
    expect = (stats["cat/loss"] + stats["vol/loss"] + stats["pos/loss"]) / 6 + stats["agent/loss"] / 2
    assert np.isclose(float(total.detach()), expect, rtol=1e-5)
    # and the agent branch equals a direct recomputation from the network outputs
    logits, values, _ = agent(batch.obs, batch.agent_hidden0, batch.masks)
    *_, l_agent = _direct(logits, batch.agent_action, batch.agent_logp, batch.agent_adv, values, batch.agent_value,
                          batch.agent_ret, cfg)
    assert np.isclose(stats["agent/loss"], l_agent, rtol=1e-4, atol=1e-6)
    # L^ν = (L^cat + L^vol + L^pos) / 3
    assert np.isclose(stats["attacker/loss"], (stats["cat/loss"] + stats["vol/loss"] + stats["pos/loss"]) / 3,
                      rtol=1e-5)


def test_fixed_heads_get_no_gradient():
    agent, attacker = small_nets()
    cfg = PPOConfig()
    batch = with_advantages(random_batch(agent, attacker, learned=(True, False, False)), cfg)  # saavn:P
    branches = learned_branches(batch)
    assert branches == {"agent": True, "pos": True, "vol": False, "cat": False}
    loss, stats = joint_loss(agent, attacker, batch, cfg, branches)
    assert "vol/loss" not in stats and "cat/loss" not in stats
    loss.backward()
    net = attacker.nets[0]
    for head in ("vol", "cat"):
        for p in list(net.actors[head].parameters()) + list(net.critics[head].parameters()):
            assert p.grad is None or float(p.grad.abs().max()) == 0.0
    assert float(net.actors["pos"].weight.grad.abs().max()) > 0
    assert float(net.critics["pos"].weight.grad.abs().max()) > 0
    assert float(agent.actor.weight.grad.abs().max()) > 0


def test_partially_learned_attackers_mask_entries():
    # two attackers: only attacker 0 learns its volume; attacker 1's volume head must get no gradient
    agent, attacker = small_nets(num_attackers=2)
    cfg = PPOConfig()
    batch = random_batch(agent, attacker, N=2)
    batch.attacker_learned = torch.tensor([[True, True, True], [True, False, True]])
    batch = with_advantages(batch, cfg)
    loss, _ = joint_loss(agent, attacker, batch, cfg, learned_branches(batch))
    loss.backward()
    assert float(attacker.nets[1].actors["vol"].weight.grad.abs().max()) == 0.0
    assert float(attacker.nets[0].actors["vol"].weight.grad.abs().max()) > 0


def test_update_improves_surrogate_and_reports_stats():
    agent, attacker = small_nets()
    cfg = PPOConfig()
    batch = with_advantages(random_batch(agent, attacker), cfg)
    learner = PPOLearner(agent, attacker, cfg)
    before, _ = joint_loss(agent, attacker, batch, cfg, learned_branches(batch))
    stats = learner.update(batch)
    after, _ = joint_loss(agent, attacker, batch, cfg, learned_branches(batch))
    assert float(after.detach()) < float(before.detach())
    assert set(stats.branches) == {"agent", *HEADS}
    for j in ("agent", *HEADS):
        for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "loss"):
            assert np.isfinite(getattr(stats.branches[j], k))
            assert stats.flat()[f"{j}/{k}"] == getattr(stats.branches[j], k)   # the stored names
    assert stats.grad_norm > 0 and stats.side == "joint"


def test_idl_alternates_between_agent_and_attacker():
    agent, attacker = small_nets()
    cfg = PPOConfig()
    batch = with_advantages(random_batch(agent, attacker), cfg)
    learner = PPOLearner(agent, attacker, cfg, mode="idl")
    snap = lambda m: [p.detach().clone() for p in m.parameters()]  # noqa: E731
    changed = lambda m, s: any(not torch.equal(p, q) for p, q in zip(m.parameters(), s))  # noqa: E731
    a0, v0 = snap(agent), snap(attacker)
    assert learner.update(batch).side == "agent"
    assert changed(agent, a0) and not changed(attacker, v0)
    a1, v1 = snap(agent), snap(attacker)
    assert learner.update(batch).side == "attacker"
    assert changed(attacker, v1) and not changed(agent, a1)
    assert set(learner.optimizers) == {"agent", "attacker"}
