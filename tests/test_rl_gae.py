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


def _vtrace_reference(r, v, boot, rho, gamma, lam):
    """Espeholt et al. (2018) Eq. 1 for one env without episode ends, summed literally:
    v_s = V_s + Σ_{t≥s} γ^{t−s} (Π_{i=s}^{t−1} c_i) ρ_t δ_t with δ_t = r_t + γV_{t+1} − V_t and c_i = λ·ρ_i."""
    T = len(r)
    nxt = list(v[1:]) + [boot]
    delta = [r[t] + gamma * nxt[t] - v[t] for t in range(T)]
    out = []
    for s in range(T):
        acc, prod = 0.0, 1.0
        for t in range(s, T):
            acc += gamma ** (t - s) * prod * rho[t] * delta[t]
            prod *= lam * rho[t]
        out.append(v[s] + acc)
    return torch.tensor(out)


def test_gae_with_importance_weights_gives_the_vtrace_targets():
    g = torch.Generator().manual_seed(0)
    T = 7
    r, v, rho = torch.randn(T, 1, generator=g), torch.randn(T, 1, generator=g), torch.rand(T, 1, generator=g)
    boot, d = torch.randn(1, generator=g), torch.zeros(T, 1, dtype=torch.bool)
    _, ret = gae(r, v, d, boot, 0.9, 0.8, rho=rho)
    ref = _vtrace_reference(r[:, 0].tolist(), v[:, 0].tolist(), float(boot), rho[:, 0].tolist(), 0.9, 0.8)
    assert torch.allclose(ret[:, 0], ref, atol=1e-5)


def test_gae_at_unit_importance_weights_is_gae_and_weights_stop_at_episode_ends():
    g = torch.Generator().manual_seed(1)
    r, v = torch.randn(6, 3, 2, generator=g), torch.randn(6, 3, 2, generator=g)
    d = torch.zeros(6, 3, dtype=torch.bool)
    d[2, 1] = True
    boot = torch.randn(3, 2, generator=g)
    plain = gae(r, v, d, boot, 0.99, 0.95)
    ones = gae(r, v, d, boot, 0.99, 0.95, rho=torch.ones(6, 3, 2))
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(plain, ones))
    # a zero weight before an episode end changes nothing after it: the weights never cross a done
    rho = torch.ones(6, 3, 2)
    rho[1, 1] = 0.0
    adv, _ = gae(r, v, d, boot, 0.99, 0.95, rho=rho)
    assert torch.allclose(adv[2:, 1], plain[0][2:, 1]) and torch.equal(adv[1, 1], torch.zeros(2))
