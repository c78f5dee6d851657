from saavn_common.rl.train_gym import train_gym


def test_ppo_core_learns_cartpole_quickly(tmp_path):
    # the full 3-seed 500k-step proof is `saavn train-gym` (see the closing note); this is the short smoke
    res = train_gym("CartPole-v1", seed=0, steps=20_000, out=tmp_path)
    assert res.steps >= 19_000
    assert res.final_mean_return > 60        # a random policy averages ~22
    assert (tmp_path / "CartPole-v1_seed0.json").is_file()
