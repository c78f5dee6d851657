import torch

from saavn_common.rl.config import PPOConfig
from saavn_common.rl.ppo import with_advantages
from saavn_common.rl.sa_mdp import _kl, make_regularizer, perturb_step, pgd_delta

from rl_helpers import random_batch, small_nets


def test_pgd_stays_in_the_linf_ball_and_increases_kl():
    agent, _ = small_nets()
    T, B, eps = 3, 4, 0.3
    g = torch.Generator().manual_seed(0)
    obs = {"depth": torch.rand(T, B, 40, 40, 1, generator=g), "spectrogram": torch.rand(T, B, 65, 26, 2, generator=g)}
    masks, h0 = torch.ones(T, B), torch.zeros(B, agent.hidden_size)
    with torch.no_grad():
        clean = torch.log_softmax(agent(obs, h0, masks)[0], -1)
    kl = lambda d: float(_kl(clean, agent({**obs, "spectrogram": obs["spectrogram"] + d}, h0, masks)[0]).mean().detach())  # noqa
    start = pgd_delta(agent, obs, h0, masks, eps, 0, 0.25, torch.Generator().manual_seed(1))
    assert float(start.abs().max()) == 0.0
    rand = (torch.rand(obs["spectrogram"].shape, generator=torch.Generator().manual_seed(1)) * 2 - 1) * eps
    delta = pgd_delta(agent, obs, h0, masks, eps, 10, 0.25, torch.Generator().manual_seed(1))
    assert float(delta.abs().max()) <= eps + 1e-6
    assert kl(delta) > kl(rand) > 0
    # no gradient leaks into the policy's parameters
    assert all(p.grad is None for p in agent.parameters())


def test_perturb_step_touches_only_the_spectrogram():
    agent, _ = small_nets()
    cfg = PPOConfig(sa_epsilon=0.2, sa_steps=2)
    obs = {"depth": torch.rand(2, 40, 40, 1), "spectrogram": torch.rand(2, 65, 26, 2)}
    adv = perturb_step(agent, obs, torch.zeros(2, agent.hidden_size), torch.ones(2), cfg)
    assert torch.equal(adv["depth"], obs["depth"])
    d = adv["spectrogram"] - obs["spectrogram"]
    assert 0 < float(d.abs().max()) <= 0.2 + 1e-6


def test_sa_regularizer_is_differentiable_and_nonnegative():
    agent, _ = small_nets()
    cfg = PPOConfig(sa_epsilon=0.2, sa_steps=2, sa_reg_coef=0.1)
    mb = with_advantages(random_batch(agent, None), cfg)
    reg = make_regularizer(cfg)(agent, mb)
    assert float(reg.detach()) >= 0
    reg.backward()
    assert float(agent.actor.weight.grad.abs().max()) > 0


def _spectrogram_std(tree, audio) -> float:
    """Spread of the agent's spectrogram over random walks (3 episodes × 20 steps) at the given audio settings."""
    import numpy as np

    from saavn_common.data import SoundSpacesData
    from saavn_common.env.config import EnvConfig
    from saavn_common.env.gym_env import SaavnGymEnv

    env = SaavnGymEnv(SoundSpacesData(tree, "mp3d"), "train_telephone", EnvConfig(audio=audio), seed=0)
    rng, xs = np.random.default_rng(0), []
    for ep in range(3):
        obs, _ = env.reset(seed=ep)
        for _ in range(20):
            xs.append(obs["spectrogram"])
            obs, _, done, trunc, _ = env.step(int(rng.integers(1, 4)))
            if done or trunc:
                break
    return float(np.std(np.stack(xs)))


def test_tiny_preset_epsilon_is_as_strong_relative_to_its_input_as_the_default(tmp_path_factory):
    """SA-MDP's ε is in spectrogram units: the tiny preset's unit-amplitude spectrogram is ~10× narrower than the
    default PCM-scale one, so its ε must shrink with it (at the default 0.5 it was 1.7 σ: SA-MDP never learned)."""
    from saavn_common.run_config import build_config

    from shared_trees import tiny_four_episode_tree

    tree = tiny_four_episode_tree(tmp_path_factory)
    ratio = {}
    for preset in ("tiny", "paper"):
        cfg = build_config(preset, "sa-mdp", 1000, [], 0, "cpu", None)
        ratio[preset] = cfg.ppo.sa_epsilon / _spectrogram_std(tree, cfg.env.audio)
    assert 0.05 < ratio["paper"] < 0.5, ratio  # the default: a perturbation well inside the signal's spread
    assert 0.5 < ratio["tiny"] / ratio["paper"] < 2.0, ratio
