"""Attacker head modes: learned / random / fix, sliding vs skipping volume, unseen categories, N attackers."""

import numpy as np
import pytest

from env_world import episode, source
from saavn_common.env import AttackerConfig, EnvConfig, VectorEnv
from saavn_common.errors import ConfigError


def _eps(sc):
    return [episode(sc, 0, 0, 15), episode(sc, 12, 90, 3, sound="birds", eid="1")]


def _venv(att: AttackerConfig, n: int = 1, k: int = 3, max_steps: int = 20, seed: int = 0) -> VectorEnv:
    return VectorEnv(source(episodes=_eps, rows=4, cols=4), None, num_envs=k,
                     cfg=EnvConfig(num_attackers=n, attacker=att, max_steps=max_steps), seed=seed)


def _run(env: VectorEnv, steps: int, attacker_action=None):
    env.reset()
    rng = np.random.default_rng(1)
    states, applied, dones = [env.attacker_state()], [], []
    for _ in range(steps):
        _, _, d, info = env.step(rng.integers(1, 4, size=env.num_envs), attacker_action)
        states.append(env.attacker_state())
        applied.append(info["attacker_applied"])
        dones.append(d)
    return np.array(states), np.array(applied), np.array(dones)


def test_fix_heads_stay_fixed_within_episodes():
    env = _venv(AttackerConfig(pos="fix", pos_fix_action=0, vol="fix", vol_fix=0.9, cat="fix", cat_fix="person6"))
    states, applied, dones = _run(env, 60)
    bank = env.source.sounds
    assert (states[..., 2] == 9).all() and (states[..., 3] == bank.index("person6")).all()
    assert (applied[..., 0] == 0).all()
    for t in range(1, len(states)):
        same_episode = ~dones[t - 1]
        np.testing.assert_array_equal(states[t][same_episode, :, :2], states[t - 1][same_episode, :, :2])
    # a new episode draws a new random start: over many resets the start nodes differ
    assert len(np.unique(states[..., 0])) > 1


def test_fix_position_with_a_constant_motion_keeps_that_motion():
    env = _venv(AttackerConfig(pos="fix", pos_fix_action=2, vol="random", cat="random"))
    states, applied, _ = _run(env, 10)
    assert (applied[..., 0] == 2).all()
    assert ((states[1:, ..., 1] - states[:-1, ..., 1]) % 360 == 90).all()   # turns left every step, in place


def test_sliding_volume_never_jumps_more_than_one_level():
    env = _venv(AttackerConfig(vol="random", vol_motion="sliding"), n=2)
    states, _, dones = _run(env, 120)
    vol = states[..., 2]
    jumps = np.abs(np.diff(vol, axis=0))[~dones[:, :, None].repeat(2, axis=2)]
    assert jumps.max() <= 1 and (jumps == 1).any()
    # learned + sliding, level head (before): requests are clipped to the ±0.1 neighbourhood
    env = _venv(AttackerConfig(pos="learned", vol="learned", cat="learned", vol_motion="sliding", slide_head="level"),
                k=1)
    env.reset()
    v0 = env.attacker_state()[0, 0, 2]
    _, _, _, info = env.step([2], np.array([[[0, 10 if v0 < 9 else 0, 1]]]))
    assert abs(int(info["attacker_applied"][0, 0, 1]) - int(v0)) == 1


def test_skipping_volume_jumps_anywhere():
    states, _, _ = _run(_venv(AttackerConfig(vol="random", vol_motion="skipping")), 200)
    assert np.abs(np.diff(states[..., 2], axis=0)).max() > 1
    assert set(np.unique(states[..., 2])) == set(range(11))


def test_random_heads_change_and_learned_heads_follow_the_caller():
    states, applied, _ = _run(_venv(AttackerConfig(cat_pool="all")), 100)
    assert set(np.unique(applied[..., 0])) == {0, 1, 2, 3}
    assert len(np.unique(applied[..., 2])) == 4
    env = _venv(AttackerConfig(pos="learned", vol="learned", cat="learned", cat_pool="all", cat_head="all"), n=2, k=2)
    act = np.array([[[3, 4, 1], [0, 10, 2]], [[2, 0, 0], [1, 5, 3]]])
    _, applied, _ = _run(env, 5, act)
    np.testing.assert_array_equal(applied[-1], act)
    with pytest.raises(ValueError):
        env.step([1, 1], None)


def test_unseen_category_pool():
    heard = _venv(AttackerConfig(cat="random", cat_pool="heard"))
    unseen = _venv(AttackerConfig(cat="random", cat_pool="unheard"))
    fan = heard.source.sounds.index("fan")          # the bank's held-out sound
    _, a_heard, _ = _run(heard, 80)
    _, a_unseen, _ = _run(unseen, 20)
    tel = heard.source.sounds.index("telephone")     # the goal sound: not an attacker sound in training either
    assert fan not in set(np.unique(a_heard[..., 2])) and tel not in set(np.unique(a_heard[..., 2]))
    assert len(np.unique(a_heard[..., 2])) == 2
    assert set(np.unique(a_unseen[..., 2])) == {fan}
    # the head holds the heard sounds (no fan, no telephone); an unheard env folds every head action into its pool
    assert heard.head_sizes["cat"] == 2 and heard.cat_allowed.all() and unseen.cat_allowed.all()
    with pytest.raises(ConfigError):
        _venv(AttackerConfig(cat_pool="unheard", unheard=["nosuch"]))


def test_attacker_changes_the_observation_and_n_attackers_each_move():
    clean = _venv(AttackerConfig(), n=0, k=1)
    attacked = _venv(AttackerConfig(vol="fix", vol_fix=1.0), n=3, k=1)
    oc, oa = clean.reset(), attacked.reset()
    assert attacked.attacker_state().shape == (1, 3, 4)
    assert not np.array_equal(oc["spectrogram"], oa["spectrogram"])
    states, _, _ = _run(attacked, 30)
    for i in range(3):
        assert len(np.unique(states[:, 0, i, 0])) > 1


def test_attacker_spec_parsing():
    a = AttackerConfig.parse("pos=fix,vol=fix,vol_fix=0.1,cat=fix,cat_fix=person6,vol_motion=sliding")
    assert (a.pos, a.vol, a.vol_fix_index, a.cat_fix, a.vol_motion) == ("fix", "fix", 1, "person6", "sliding")
    with pytest.raises(ConfigError):
        AttackerConfig.parse("pos=sideways")
    with pytest.raises(ConfigError):
        AttackerConfig.parse("colour=red")


def test_heard_plus_goal_pool_lets_the_attacker_play_the_goals_own_sound():
    decoy = _venv(AttackerConfig(cat="random", cat_pool="heard+goal", cat_head="heard+goal"))
    tel = decoy.source.sounds.index("telephone")
    fan = decoy.source.sounds.index("fan")
    _, applied, _ = _run(decoy, 80)
    played = set(np.unique(applied[..., 2]).tolist())
    assert tel in played and fan not in played and len(played) == 3   # the 2 heard sounds and the goal's
    assert decoy.head_sizes["cat"] == 3   # a learned head can choose the decoy too
