"""The Random baseline: uniform over MOVE_FORWARD / TURN_LEFT / TURN_RIGHT, with perfect stopping (STOP is taken
automatically when the agent stands on the goal node)."""

from __future__ import annotations

import numpy as np

from .sim import STOP


class RandomPolicy:
    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, on_goal: np.ndarray) -> np.ndarray:
        """(K,) bool on-goal flags → (K,) int64 actions."""
        on_goal = np.asarray(on_goal, dtype=bool)
        actions = self.rng.integers(1, 4, size=on_goal.shape).astype(np.int64)
        actions[on_goal] = STOP
        return actions
