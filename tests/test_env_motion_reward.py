"""Motion, reward and episode end against hand-built graphs (SoundSpaces semantics)."""

import numpy as np
import pytest

from env_world import episode, make_scene, source
from saavn_common.env import EnvConfig, VectorEnv
from saavn_common.env.sim import FORWARD, LEFT, RIGHT, STOP, move

# grid: node r*3+c at (x=c, z=r); theta 0 faces -z, 90 faces -x, 180 faces +z, 270 faces +x


def test_forward_follows_heading_and_turns_are_90_degrees():
    s = make_scene()
    assert move(s, 4, 0, FORWARD) == (1, 0, False)
    assert move(s, 4, 90, FORWARD) == (3, 90, False)
    assert move(s, 4, 180, FORWARD) == (7, 180, False)
    assert move(s, 4, 270, FORWARD) == (5, 270, False)
    assert move(s, 4, 0, LEFT) == (4, 90, False)
    assert move(s, 4, 0, RIGHT) == (4, 270, False)
    assert move(s, 4, 90, STOP) == (4, 90, False)


def test_collision_leaves_agent_in_place():
    s = make_scene(missing_edges=[(4, 5)])
    assert move(s, 4, 270, FORWARD) == (4, 270, True)   # edge removed
    assert move(s, 0, 0, FORWARD) == (0, 0, True)        # border


def _env(start, theta, goal, **cfg):
    src = source(episodes=lambda sc: [episode(sc, start, theta, goal)])
    return VectorEnv(src, None, num_envs=1, cfg=EnvConfig(**cfg), seed=0)


def test_reward_is_slack_plus_geodesic_progress_plus_success():
    env = _env(0, 180, 8)          # start (0,0) facing +z, goal (2,2): geodesic 4 m
    env.reset()
    _, r, d, _ = env.step([FORWARD])   # to node 3: one step closer
    assert r[0] == pytest.approx(-0.01 + 1.0) and not d[0]
    _, r, d, _ = env.step([LEFT])      # turn: no progress
    assert r[0] == pytest.approx(-0.01)
    _, r, d, _ = env.step([RIGHT])
    _, r, d, _ = env.step([RIGHT])     # now facing -x (90): forward hits the border
    assert env.sims[0].theta == 90
    _, r, d, info = env.step([FORWARD])
    assert r[0] == pytest.approx(-0.01) and env.sims[0].stats.collisions == 1
    _, r, _, _ = env.step([LEFT]); _, r, _, _ = env.step([LEFT])   # face +x (270)
    _, r, _, _ = env.step([FORWARD]); assert r[0] == pytest.approx(0.99)   # node 4
    _, r, _, _ = env.step([FORWARD]); assert r[0] == pytest.approx(0.99)   # node 5
    _, r, _, _ = env.step([RIGHT])   # face +z (180)
    _, r, _, _ = env.step([FORWARD]); assert r[0] == pytest.approx(0.99)   # node 8 = goal
    _, r, d, info = env.step([STOP])
    assert d[0] and r[0] == pytest.approx(-0.01 + 10.0)
    m = info["episodes"][0]
    assert m["success"] == 1.0 and m["length"] == 12 and m["collisions"] == 1
    assert m["spl"] == pytest.approx(1.0) and m["dtg"] == 0.0
    assert m["reward"] == pytest.approx(4 * 1.0 - 0.01 * 12 + 10.0, abs=1e-9)


def test_moving_away_is_penalised():
    env = _env(4, 0, 8)
    env.reset()
    _, r, _, _ = env.step([FORWARD])   # 4 -> 1: geodesic to 8 grows from 2 to 3
    assert r[0] == pytest.approx(-1.01)


def test_success_only_on_stop_at_goal():
    env = _env(7, 270, 8)
    env.reset()
    _, r, d, info = env.step([STOP])   # STOP next to the goal: episode ends, no success
    assert d[0] and not info["truncated"][0]
    assert info["episodes"][0]["success"] == 0.0 and r[0] == pytest.approx(-0.01)
    # standing on the goal without STOP is not success; STOP there is
    _, r, d, info = env.step([FORWARD])   # 7 -> 8: on the goal now
    assert not d[0] and r[0] == pytest.approx(0.99)
    _, r, d, info = env.step([LEFT])      # still on goal, no bonus
    assert not d[0] and r[0] == pytest.approx(-0.01)
    _, r, d, info = env.step([STOP])
    assert d[0] and info["episodes"][0]["success"] == 1.0 and r[0] == pytest.approx(9.99)


def test_step_limit_truncates_and_auto_resets():
    env = _env(0, 0, 8, max_steps=5)
    obs0 = env.reset()
    for t in range(5):
        obs, r, d, info = env.step([LEFT])
    assert d[0] and info["truncated"][0]
    m = info["episodes"][0]
    assert m["success"] == 0.0 and m["length"] == 5 and m["dtg"] == 4.0 and m["ndtg"] == 1.0
    assert env.sims[0].node == 0 and env.sims[0].stats.steps == 0     # reset to the episode start
    np.testing.assert_array_equal(obs["spectrogram"], obs0["spectrogram"])
