"""The sound attacker (paper appx. C): a bodiless emitter on the graph with a hybrid action (pos, vol, cat).

Each head runs in its own mode: ``learned`` (the caller's action), ``random`` (uniform every step) or ``fix``
(position: a constant motion after a random start in each episode; volume/category: a constant set in config).
Volume moves either by ``skipping`` (any level) or ``sliding`` (the next level within one 0.1 step of the current).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .config import HEADS, NUM_VOLUMES, AttackerConfig

NUM_MOTIONS = 4  # 0 STOP (= stay), 1 forward, 2 left, 3 right: the agent's motions


@dataclass
class AttackerState:
    node: int
    theta: int
    vol: int  # index 0..10, alpha = vol / 10
    cat: int  # index into the sound bank

    @property
    def alpha(self) -> float:
        return self.vol / (NUM_VOLUMES - 1)


class AttackerHeads:
    """Resolves an :class:`AttackerConfig` against a sound bank and applies one attacker's actions."""

    def __init__(self, cfg: AttackerConfig, sounds) -> None:
        self.cfg = cfg
        self.num_categories = len(sounds.names)
        unheard = list(cfg.unheard) or list(getattr(sounds, "unheard", []))
        bad = [u for u in unheard if u not in sounds.names]
        if bad:
            raise ConfigError(f"config key 'attacker.unheard': {bad[0]!r} is not in the sound bank")
        unheard_idx = sorted(sounds.index(u) for u in unheard)
        goal = getattr(sounds, "goal", None)
        goal = ["telephone"] if goal is None else goal
        goal_idx = {sounds.index(g) for g in goal if g in sounds.names}
        every = list(range(self.num_categories))
        if cfg.cat_pool == "all":
            pool = every
        elif cfg.cat_pool == "heard":  # the paper's "unseen in training": no goal sound, no held-out sound
            pool = [i for i in every if i not in set(unheard_idx) and i not in goal_idx]
        else:
            pool = unheard_idx
        if not pool:
            raise ConfigError(f"config key 'attacker.cat_pool': pool '{cfg.cat_pool}' is empty for this sound bank"
                              " (set attacker.unheard to the held-out sounds)")
        self.pool = np.asarray(pool, dtype=np.int64)
        self.allowed = np.zeros(self.num_categories, dtype=bool)
        self.allowed[self.pool] = True
        if cfg.cat_fix:
            if cfg.cat_fix not in sounds.names:
                raise ConfigError(f"config key 'attacker.cat_fix': sound {cfg.cat_fix!r} is not in the sound bank")
            self.cat_fix = sounds.index(cfg.cat_fix)
        else:
            person = [p for p in getattr(sounds, "person", []) if p in sounds.names]
            self.cat_fix = sounds.index(person[0]) if person else int(self.pool[0])
        self.learned = tuple(h for h in HEADS if getattr(cfg, h) == "learned")

    def reset(self, rng: np.random.Generator, nodes: np.ndarray, goal: int) -> AttackerState:
        """Random start node (not the goal when the scene has another) and heading; initial volume and category."""
        candidates = nodes[nodes != goal] if len(nodes) > 1 else nodes
        node = int(candidates[rng.integers(len(candidates))])
        theta = int(rng.integers(4)) * 90
        vol = self.cfg.vol_fix_index if self.cfg.vol == "fix" else int(rng.integers(NUM_VOLUMES))
        cat = self.cat_fix if self.cfg.cat == "fix" else int(self.pool[rng.integers(len(self.pool))])
        return AttackerState(node, theta, vol, cat)

    def choose(self, state: AttackerState, action: np.ndarray | None, rng: np.random.Generator) -> tuple[int, int, int]:
        """The (motion, volume index, category index) actually applied this step."""
        cfg = self.cfg
        if self.learned and action is None:
            raise ValueError(f"attacker heads {self.learned} are 'learned' but no attacker action was given")
        # position
        if cfg.pos == "learned":
            pos = int(action[0])
            if not 0 <= pos < NUM_MOTIONS:
                raise ValueError(f"attacker pos action {pos} outside 0..3")
        elif cfg.pos == "random":
            pos = int(rng.integers(NUM_MOTIONS))
        else:
            pos = cfg.pos_fix_action
        # volume
        if cfg.vol == "fix":
            vol = cfg.vol_fix_index
        else:
            if cfg.vol == "learned":
                vol = int(action[1])
                if not 0 <= vol < NUM_VOLUMES:
                    raise ValueError(f"attacker vol action {vol} outside 0..10")
                if cfg.vol_motion == "sliding":
                    vol = min(max(vol, state.vol - 1), state.vol + 1)
            elif cfg.vol_motion == "sliding":
                lo, hi = max(0, state.vol - 1), min(NUM_VOLUMES - 1, state.vol + 1)
                vol = int(rng.integers(lo, hi + 1))
            else:
                vol = int(rng.integers(NUM_VOLUMES))
        # category
        if cfg.cat == "fix":
            cat = self.cat_fix
        elif cfg.cat == "random":
            cat = int(self.pool[rng.integers(len(self.pool))])
        else:
            cat = int(action[2])
            if not 0 <= cat < self.num_categories:
                raise ValueError(f"attacker cat action {cat} outside 0..{self.num_categories - 1}")
            if not self.allowed[cat]:  # a held-out category: deterministically folded into the pool
                cat = int(self.pool[cat % len(self.pool)])
        return pos, vol, cat
