"""Run whole episodes of a policy in a VectorEnv and collect their metrics (used by ``saavn env rollout``)."""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np

from .vector import VectorEnv

log = logging.getLogger(__name__)


def run_episodes(env: VectorEnv, policy: Callable[[VectorEnv, dict], np.ndarray], episodes: int,
                 attacker_policy: Callable[[VectorEnv, dict], np.ndarray] | None = None) -> list[dict]:
    """Play until the split's first ``episodes`` episodes (sequential order) have finished; their metric dicts.

    With ``episode_order="sequential"`` env k plays episodes k, k+K, ...; finished episodes whose position is past
    ``episodes`` are discarded, so every requested episode is counted exactly once whatever K is.
    """
    if env.cfg.episode_order != "sequential":
        raise ValueError("run_episodes needs episode_order='sequential' (each episode counted once)")
    if episodes > len(env.source.episodes):
        log.warning("%d episodes asked, the split has %d: episodes are replayed (with fresh random actions)",
                    episodes, len(env.source.episodes))
    obs = env.reset()
    done_eps: dict[int, dict] = {}
    t0, steps = time.perf_counter(), 0
    while len(done_eps) < episodes:
        act = policy(env, obs)
        att = attacker_policy(env, obs) if attacker_policy is not None else None
        obs, _, _, info = env.step(act, att)
        steps += env.num_envs
        for m in info["episodes"]:
            if m["seq"] < episodes:
                done_eps[m["seq"]] = m
    log.info("%d episodes, %d env steps in %.1f s", len(done_eps), steps, time.perf_counter() - t0)
    return [done_eps[k] for k in sorted(done_eps)]
