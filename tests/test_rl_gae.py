import torch

from saavn_common.rl.config import PPOConfig
from saavn_common.rl.ppo import gae, with_advantages
from saavn_common.rl.trajectory import Batch


def test_gae_matches_hand_computed_case():
    # T=3, one env, the episode ends after step 1; γ=0.9, λ=0.8
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    d = torch.tensor([[False], [True], [False]])
    adv, ret = gae(r, v, d, torch.tensor([2.0]), gamma=0.9, lam=0.8)
    # δ2 = 3 + .9·2 − 1.5 = 3.3; δ1 = 2 − 1 = 1 (terminal); δ0 = 1 + .9·1 − .5 = 1.4; Â0 = 1.4 + .72·1 = 2.12
    assert torch.allclose(adv[:, 0], torch.tensor([2.12, 1.0, 3.3]))
    assert torch.allclose(ret[:, 0], torch.tensor([2.62, 2.0, 4.8]))


def test_gae_broadcasts_dones_over_attacker_axes():
    r = torch.ones(4, 2, 3, 3)
    v = torch.zeros(4, 2, 3, 3)
    d = torch.zeros(4, 2, dtype=torch.bool)
    d[1, 0] = True
    adv, _ = gae(r, v, d, torch.zeros(2, 3, 3), 1.0, 1.0)
    assert torch.allclose(adv[:, 0, 1, 2], torch.tensor([2.0, 1.0, 2.0, 1.0]))
    assert torch.allclose(adv[:, 1, 0, 0], torch.tensor([4.0, 3.0, 2.0, 1.0]))


def test_attacker_advantage_is_zero_sum_negation_of_agent():
    T, B, N = 5, 2, 1
    rewards = torch.rand(T, B) + 0.5          # positive rewards are good for the agent, bad for the attacker
    z = torch.zeros
    batch = Batch(obs={}, masks=torch.ones(T, B), rewards=rewards, dones=z(T, B, dtype=torch.bool),
                  agent_hidden0=z(B, 0), agent_action=z(T, B, dtype=torch.long), agent_logp=z(T, B),
                  agent_value=z(T, B), agent_bootstrap=z(B), attacker_hidden0=z(B, N, 0),
                  attacker_action=z(T, B, N, 3, dtype=torch.long), attacker_prev_action=z(T, B, N, 3, dtype=torch.long),
                  attacker_logp=z(T, B, N, 3), attacker_value=z(T, B, N, 3), attacker_bootstrap=z(B, N, 3),
                  attacker_learned=torch.ones(N, 3, dtype=torch.bool))
    out = with_advantages(batch, PPOConfig())
    assert (out.agent_adv > 0).all()
    assert (out.attacker_adv < 0).all()
    for i in range(3):
        assert torch.allclose(out.attacker_adv[:, :, 0, i], -out.agent_adv)
    # the 'total' critic option gives every head the same (negated) advantage when critics agree
    tot = with_advantages(batch, PPOConfig(attacker_advantage="total"))
    assert torch.allclose(tot.attacker_adv[..., 0, 1], -out.agent_adv)
