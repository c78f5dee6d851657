"""Record a few full evaluation episodes (agent/attacker poses, actions, volumes, categories, rewards) as
``EpisodeTrace``s, through the ``observer`` hook of ``rl.evaluation.evaluate``.

The sampled episodes are the first ``limit`` positions of the split (``NavSim.episode_seq``), so every evaluated
version records the same start/goal pairs and their maps can be compared across versions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from saavn_common.bus.recording import EpisodeRecord, EpisodeTrace
from saavn_common.env.sim import move


class Interrupted(Exception):
    """Raised from the observer to abort an evaluation (service stopping)."""


class EpisodeSampler:
    """``evaluate(..., observer=EpisodeSampler(...))``; afterwards ``records`` holds (EpisodeRecord, scene)."""

    def __init__(self, env: str, split: str, policy_version: int, limit: int, stop=None) -> None:
        self.env, self.split, self.version, self.limit = env, split, int(policy_version), int(limit)
        self.stop = stop  # a threading.Event: set -> abort at the next step
        self.records: list[tuple[EpisodeRecord, Any]] = []
        self._traces: list[EpisodeTrace | None] = []
        self._prev: list[tuple[int, int, np.ndarray] | None] = []
        self._taken: set[int] = set()

    # --- observer protocol ----------------------------------------------------------------------------------------
    def reset(self, venv) -> None:
        K = venv.num_envs
        self._traces, self._prev = [None] * K, [None] * K
        att = self._attackers(venv)
        for k, sim in enumerate(venv.sims):
            self._begin(k, sim, att[k], venv.num_attackers)

    def step(self, venv, action: np.ndarray, reward: np.ndarray, done: np.ndarray, info: dict) -> None:
        if self.stop is not None and self.stop.is_set():
            raise Interrupted()
        if not any(t is not None for t in self._traces) and len(self._taken) >= self.limit:
            return
        att = self._attackers(venv)
        applied = info["attacker_applied"]
        finished = {int(e["env"]): e for e in info["episodes"]}
        for k, sim in enumerate(venv.sims):
            trace = self._traces[k]
            if trace is not None:
                trace.step(int(action[k]), float(reward[k]), applied[k])
                if done[k]:
                    # the env has already reset: rebuild the final pose from the pose before the step + the actions
                    node, theta, prev_att = self._prev[k]  # type: ignore[misc]
                    node, theta, _ = move(trace.scene, node, theta, int(action[k]))
                    rows = [(move(trace.scene, int(a[0]), int(a[1]), int(ap[0]))[:2] + (int(ap[1]), int(ap[2])))
                            for a, ap in zip(prev_att, applied[k])]
                    trace.pose(node, theta, np.asarray(rows, np.int64).reshape(-1, 4))
                    self.records.append((trace.finish(_scalars(finished.get(k, {}))), trace.scene))
                    self._traces[k] = None
                else:
                    trace.pose(sim.node, sim.theta, att[k])
                    self._prev[k] = (sim.node, sim.theta, att[k])
            if done[k]:
                self._begin(k, sim, att[k], venv.num_attackers)

    # --- helpers --------------------------------------------------------------------------------------------------
    @staticmethod
    def _attackers(venv) -> np.ndarray:
        if venv.num_attackers:
            return venv.attacker_state()
        return np.zeros((venv.num_envs, 0, 4), np.int64)

    def _begin(self, k: int, sim, att: np.ndarray, num_attackers: int) -> None:
        seq = int(getattr(sim, "episode_seq", -1))
        if not 0 <= seq < self.limit or seq in self._taken:
            return
        self._taken.add(seq)
        trace = EpisodeTrace(sim.scene, sim.episode.episode_id, sim.goal, env=self.env, split=self.split,
                             policy_version=self.version, sound=str(sim.episode.sound), num_attackers=num_attackers)
        trace.pose(sim.node, sim.theta, att)
        self._traces[k] = trace
        self._prev[k] = (sim.node, sim.theta, att)


def _scalars(metrics: dict) -> dict:
    out = {}
    for k, v in metrics.items():
        if isinstance(v, (np.generic,)):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out
