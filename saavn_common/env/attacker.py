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
    taken: tuple[int, int, int] = (0, 0, 0)
    """the last step's (motion, volume action, category action) in the heads' action spaces (what PPO learns from:
    clamped / folded as applied); equals (motion, vol, cat) where the heads are the 11 levels and the whole bank"""

    @property
    def alpha(self) -> float:
        return self.vol / (NUM_VOLUMES - 1)


def _pools(cfg: AttackerConfig, sounds) -> tuple[list[int], list[int], list[int]]:
    """(heard, heard+goal, pool) as bank indices: heard = the bank without the goal sound(s) and the held-out
    sounds; pool = the categories this env's attacker may emit (cfg.cat_pool)."""
    unheard = list(cfg.unheard) or list(getattr(sounds, "unheard", []))
    bad = [u for u in unheard if u not in sounds.names]
    if bad:
        raise ConfigError(f"config key 'attacker.unheard': {bad[0]!r} is not in the sound bank")
    unheard_idx = {sounds.index(u) for u in unheard}
    goal = getattr(sounds, "goal", None)
    goal_idx = {sounds.index(g) for g in (["telephone"] if goal is None else goal) if g in sounds.names}
    every = list(range(len(sounds.names)))
    heard = [i for i in every if i not in unheard_idx and i not in goal_idx]  # the paper's "unseen in training"
    # heard+goal: the paper's A^cat lists 'telephone' itself, the strongest decoy (a second source of the goal's
    # own sound)
    decoy = sorted(set(heard) | goal_idx)
    pool = {"all": every, "heard": heard, "unheard": sorted(unheard_idx), "heard+goal": decoy}[cfg.cat_pool]
    if not pool:
        raise ConfigError(f"config key 'attacker.cat_pool': pool '{cfg.cat_pool}' is empty for this sound bank"
                          " (set attacker.unheard to the held-out sounds)")
    return heard, decoy, pool


class AttackerHeads:
    """Resolves an :class:`AttackerConfig` against a sound bank and applies one attacker's actions.

    Action spaces: motion 0..3; volume 0..10 (a level), or 0..2 (down/stay/up) for a sliding head with
    ``slide_head='step'``; category 0..num_categories−1 indexing :attr:`vocab` (bank indices of the head's sounds).
    """

    def __init__(self, cfg: AttackerConfig, sounds) -> None:
        self.cfg = cfg
        heard, decoy, pool = _pools(cfg, sounds)
        every = list(range(len(sounds.names)))
        vocab = {"heard": heard, "all": every, "heard+goal": decoy}[cfg.cat_head]
        self.vocab = np.asarray(vocab, dtype=np.int64)
        if not len(self.vocab):
            raise ConfigError("config key 'attacker.cat_head': no heard sound in this bank (set it to 'all')")
        self.num_categories = len(self.vocab)  # the category head's size |A^cat|
        self.step_volume = cfg.vol_motion == "sliding" and cfg.slide_head == "step"
        self.num_volumes = 3 if self.step_volume else NUM_VOLUMES  # the volume head's size
        self.pool = np.asarray(pool, dtype=np.int64)
        in_pool = np.zeros(len(every), dtype=bool)
        in_pool[self.pool] = True
        self.in_pool = in_pool
        # head entries whose sound the env lets the attacker emit (the network's mask); all where none is (fold)
        self.allowed = in_pool[self.vocab] if in_pool[self.vocab].any() else np.ones(len(self.vocab), dtype=bool)
        self._head_of = {int(c): i for i, c in enumerate(self.vocab)}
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

    def _volume(self, state: AttackerState, action: np.ndarray | None, rng: np.random.Generator) -> tuple[int, int]:
        """(volume level applied, volume action taken)."""
        cfg = self.cfg
        if cfg.vol == "fix":
            return cfg.vol_fix_index, cfg.vol_fix_index if not self.step_volume else 1
        if cfg.vol == "learned":
            a = int(action[1])
            if not 0 <= a < self.num_volumes:
                raise ValueError(f"attacker vol action {a} outside 0..{self.num_volumes - 1}")
        elif self.step_volume:
            a = int(rng.integers(3))
        elif cfg.vol_motion == "sliding":  # level head, random: uniform over the in-range neighbours
            lo, hi = max(0, state.vol - 1), min(NUM_VOLUMES - 1, state.vol + 1)
            a = int(rng.integers(lo, hi + 1))
        else:
            a = int(rng.integers(NUM_VOLUMES))
        if self.step_volume:  # the paper's sliding mode: v + {−0.1, 0, +0.1}, clamped
            vol = min(max(state.vol + a - 1, 0), NUM_VOLUMES - 1)
            return vol, vol - state.vol + 1
        if cfg.vol_motion == "sliding":
            a = min(max(a, state.vol - 1), state.vol + 1)
        return a, a

    def _category(self, action: np.ndarray | None, rng: np.random.Generator) -> tuple[int, int]:
        """(bank index applied, category action taken)."""
        cfg = self.cfg
        if cfg.cat == "fix":
            cat = self.cat_fix
        elif cfg.cat == "random":
            cat = int(self.pool[rng.integers(len(self.pool))])
        else:
            a = int(action[2])
            if not 0 <= a < self.num_categories:
                raise ValueError(f"attacker cat action {a} outside 0..{self.num_categories - 1}")
            cat = int(self.vocab[a])
            if not self.in_pool[cat]:  # a category outside the pool: deterministically folded into it
                cat = int(self.pool[a % len(self.pool)])
            return cat, self._head_of.get(cat, a)
        return cat, self._head_of.get(cat, 0)

    def choose(self, state: AttackerState, action: np.ndarray | None, rng: np.random.Generator) -> tuple[int, int, int]:
        """The (motion, volume index, category index) actually applied this step; ``state.taken`` gets the same
        step in the heads' action spaces."""
        cfg = self.cfg
        if self.learned and action is None:
            raise ValueError(f"attacker heads {self.learned} are 'learned' but no attacker action was given")
        if cfg.pos == "learned":
            pos = int(action[0])
            if not 0 <= pos < NUM_MOTIONS:
                raise ValueError(f"attacker pos action {pos} outside 0..3")
        elif cfg.pos == "random":
            pos = int(rng.integers(NUM_MOTIONS))
        else:
            pos = cfg.pos_fix_action
        vol, vol_a = self._volume(state, action, rng)
        cat, cat_a = self._category(action, rng)
        state.taken = (pos, vol_a, cat_a)
        return pos, vol, cat
