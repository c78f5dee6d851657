"""Metrics of paper appx. F on hand-computed episodes, and mean ± standard error aggregation."""

import math

import pytest

from env_world import episode, source
from saavn_common.env import EnvConfig, VectorEnv
from saavn_common.env.metrics import aggregate, episode_metrics, format_table, mean_se
from saavn_common.env.sim import FORWARD, LEFT, STOP


def test_per_episode_formulas_by_hand():
    # success along a path 1.5x the shortest: SPL = SSPL = 4/6
    m = episode_metrics(True, shortest=4.0, path=6.0, start_distance=4.0, final_distance=0.0, reward=12.0)
    assert m["spl"] == pytest.approx(2 / 3) and m["sspl"] == pytest.approx(2 / 3)
    assert (m["success"], m["dtg"], m["ndtg"]) == (1.0, 0.0, 0.0)
    # failure 1 m short of the goal after 2 m of walking on a 4 m episode: SPL 0, SSPL (1 - 1/4) * 4/4
    m = episode_metrics(False, 4.0, 2.0, 4.0, 1.0, reward=-0.5)
    assert m["spl"] == 0.0 and m["sspl"] == pytest.approx(0.75)
    assert m["dtg"] == 1.0 and m["ndtg"] == pytest.approx(0.25) and m["reward"] == -0.5
    # ended farther than it started: soft success clipped at 0
    m = episode_metrics(False, 4.0, 8.0, 4.0, 6.0, reward=-3)
    assert m["sspl"] == 0.0 and m["ndtg"] == pytest.approx(1.5)


def test_simulated_episode_metrics_match_hand_computation():
    # 3x3 grid, start node 6 (x=0, z=2) facing -z, goal node 0 (x=0, z=0): shortest 2 m
    env = VectorEnv(source(episodes=lambda sc: [episode(sc, 6, 0, 0)]), None, cfg=EnvConfig(), seed=0)
    env.reset()
    for a in (LEFT, LEFT, FORWARD, LEFT, LEFT, FORWARD, FORWARD, FORWARD):
        env.step([a])
    # LEFT,LEFT: face +z (180); FORWARD: hits the border (collision); LEFT,LEFT: face -z; FORWARD x2 -> node 0;
    # FORWARD again: border collision
    _, r, d, info = env.step([STOP])
    m = info["episodes"][0]
    assert d[0] and m["success"] == 1.0 and m["collisions"] == 2 and m["length"] == 9
    assert m["path_length"] == 2.0 and m["spl"] == 1.0 and m["sspl"] == 1.0
    assert m["reward"] == pytest.approx(2.0 - 0.01 * 9 + 10.0)


def test_aggregate_is_mean_and_standard_error():
    eps = [episode_metrics(True, 4, 4, 4, 0, 10.0, 10, 0), episode_metrics(False, 4, 8, 4, 2, -2.0, 500, 3),
           episode_metrics(True, 2, 4, 2, 0, 9.0, 20, 1)]
    agg = aggregate(eps)
    assert agg["episodes"]["n"] == 3
    assert agg["success"]["mean"] == pytest.approx(2 / 3)
    assert agg["success"]["se"] == pytest.approx(math.sqrt(((1 / 3) ** 2 * 2 + (2 / 3) ** 2) / 2 / 3))
    assert agg["spl"]["mean"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert agg["reward"]["mean"] == pytest.approx(17 / 3)
    assert agg["length"]["mean"] == pytest.approx(530 / 3) and agg["collisions"]["mean"] == pytest.approx(4 / 3)
    assert mean_se([5.0]) == (5.0, 0.0)
    table = format_table(agg)
    for label in ("SPL", "SSPL", "SR", "R_mean", "DTG", "NDTG"):
        assert label in table
