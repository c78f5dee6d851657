"""The simulator core: one navigation episode at a time on a scene graph, agent plus N sound attackers.

Semantics follow SoundSpaces 1.0 (../shared/reference/soundspaces-format.md): actions 0 STOP, 1 MOVE_FORWARD,
2 TURN_LEFT (+90°), 3 TURN_RIGHT (−90°); forward goes to the neighbour in the heading ``(270 − θ) % 360`` or leaves
the agent in place (a collision); the episode ends on STOP or at the step limit; success = STOP on the goal node;
reward = slack + (previous − current geodesic distance) × scale + success bonus.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import DataError
from .attacker import AttackerHeads, AttackerState
from .audio import AudioRenderer, Source
from .config import EnvConfig
from .metrics import episode_metrics

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
NUM_ACTIONS = 4


def move(scene, node: int, theta: int, action: int) -> tuple[int, int, bool]:
    """One SoundSpaces motion → (node, theta, collided). STOP leaves the pose unchanged."""
    if action == FORWARD:
        nxt = scene.neighbor_in_direction(node, (270 - theta) % 360)
        if nxt is None:
            return node, theta, True
        return int(nxt), theta, False
    if action == LEFT:
        return node, (theta + 90) % 360, False
    if action == RIGHT:
        return node, (theta - 90) % 360, False
    return node, theta, False


@dataclass
class EnvSource:
    """What an environment needs from the data layer: scenes by name, the sound bank, the rate, the episodes."""

    scene: Callable[[str], object]
    sounds: object
    sample_rate: int
    episodes: list
    name: str = ""
    ready: Callable[..., bool] | None = None
    """lazy trees only: ``ready(scene, node, request=True)`` says (without blocking) whether every RIR from a source
    at ``node`` is on disk, and on a miss asks the background pool for it; None = every RIR exists"""
    ready_episodes: dict = field(default_factory=dict, repr=False, compare=False)
    """lazy trees: indices of the episodes whose goal RIRs are known to be on disk (shared by the envs)"""

    @classmethod
    def from_data(cls, data, split: str) -> "EnvSource":
        episodes = data.episodes(split)
        if not episodes:
            raise DataError(f"split '{split}' of {data.root} ({data.dataset}) has no episodes")
        ready = None
        if getattr(data, "background_rirs", False):
            # never wait for room acoustics: a background process synthesises the split's goal sources first
            # (most played first), then every node of its scenes; goals and attackers stay where RIRs exist
            data.start_rir_pool(warm_order(data, episodes))
            ready = data.rir_source_ready
        return cls(data.scene, data.sounds, int(data.sample_rate), episodes, f"{data.dataset}/{split}", ready)

    @classmethod
    def from_scenes(cls, scenes: list, sounds, sample_rate: int, episodes: list) -> "EnvSource":
        """In-memory source over ``Scene.from_graph`` scenes (tests, tools)."""
        table = {s.name: s for s in scenes}

        def get(name: str):
            try:
                return table[name]
            except KeyError:
                raise DataError(f"episode refers to unknown scene '{name}'") from None

        return cls(get, sounds, int(sample_rate), list(episodes), "memory")


def warm_order(data, episodes: list) -> list[tuple[str, int]]:
    """(scene, source node) in warm-up order: the episodes' goal nodes, most frequent first, then the remaining
    nodes of their scenes."""
    counts: dict[tuple[str, int], int] = {}
    for ep in episodes:
        key = (ep.scene, data.scene(ep.scene).node_at(ep.goal_position))
        counts[key] = counts.get(key, 0) + 1
    order = sorted(counts, key=lambda k: (-counts[k], k))
    seen = set(order)
    for name in sorted({ep.scene for ep in episodes}):
        order += [(name, int(n)) for n in data.scene(name).nodes if (name, int(n)) not in seen]
    return order


@dataclass
class EpisodeStats:
    """Running per-episode quantities for the metrics of paper appx. F."""

    start_distance: float = 0.0
    path_length: float = 0.0
    reward: float = 0.0
    steps: int = 0
    collisions: int = 0
    success: bool = False
    extra: dict = field(default_factory=dict)


class _LazyPlay:
    """NavSim's part for lazy trees: play only where the RIRs exist (a complete tree never gets here)."""

    def _goal_ready(self, i: int, request: bool = True) -> bool:
        ready_eps = self.source.ready_episodes
        if i in ready_eps:
            return True
        ep = self.source.episodes[i]
        if self.source.ready(ep.scene, self.source.scene(ep.scene).node_at(ep.goal_position), request=request):
            ready_eps[i] = None
            return True
        return False

    def _ready_episode(self, first: int) -> int:
        """A shuffled episode whose goal RIRs exist: a few more draws (the misses are queued for synthesis), then
        one of those known ready; with none known yet (the very first reset), ``first`` (synthesised in-process)."""
        eps = self.source.episodes
        for _ in range(8):
            i = int(self.rng.integers(len(eps)))
            if self._goal_ready(i):
                return i
        known = list(self.source.ready_episodes)
        if known:
            return known[int(self.rng.integers(len(known)))]
        self.source.ready_episodes[first] = None   # its first observation synthesises it in-process
        return first

    def _source_nodes(self, scene) -> np.ndarray:
        """Nodes an attacker may stand on: every node, or on a lazy tree those whose RIRs exist."""
        if self.source.ready is None:
            return scene.nodes
        ok = [int(n) for n in scene.nodes if self.source.ready(scene.name, int(n), request=False)]
        return np.asarray(ok if ok else [self.goal], dtype=scene.nodes.dtype)

    def _begin(self, ep) -> object:
        """Scene, goal and sound of episode ``ep`` (no random draws)."""
        scene = self.source.scene(ep.scene)
        self.episode, self.scene = ep, scene
        self.goal = scene.node_at(ep.goal_position)
        self.sound = self.source.sounds.index(ep.sound)
        return scene


class NavSim(_LazyPlay):
    """One environment: agent pose, attackers, episode bookkeeping and observation rendering."""

    def __init__(self, source: EnvSource, cfg: EnvConfig, renderer: AudioRenderer, seed: int = 0,
                 env_index: int = 0, num_envs: int = 1) -> None:
        self.source = source
        self.cfg = cfg
        self.renderer = renderer
        self.seed(seed)
        self.env_index = env_index
        self.num_envs = num_envs
        self._next_seq = env_index
        self.heads = AttackerHeads(cfg.attacker, source.sounds)
        self.num_attackers = cfg.num_attackers
        self.attackers: list[AttackerState] = []
        self.applied = np.zeros((self.num_attackers, 3), np.int64)
        self.episode = None
        self.scene = None

    # --- episodes -----------------------------------------------------------------------------------------------
    def seed(self, seed: int) -> None:
        # separate streams, so that adding an attacker or depth noise never changes which episodes are played
        ep, att, noise = np.random.SeedSequence(seed).spawn(3)
        self.rng = np.random.default_rng(ep)
        self.attacker_rng = np.random.default_rng(att)
        self.noise_rng = np.random.default_rng(noise)
        self._next_seq = getattr(self, "env_index", 0)

    def _pick_episode(self):
        eps = self.source.episodes
        if self.cfg.episode_order == "sequential":
            # exact order even on a lazy tree (evaluation): a goal whose RIRs are missing is synthesised in-process
            self.episode_seq = self._next_seq  # position in the (cycled) split: env i plays i, i+K, i+2K, ...
            self._next_seq += self.num_envs
            return eps[self.episode_seq % len(eps)]
        self.episode_seq = int(self.rng.integers(len(eps)))
        if self.source.ready is not None and not self._goal_ready(self.episode_seq):
            self.episode_seq = self._ready_episode(self.episode_seq)
        return eps[self.episode_seq]

    def reset(self, episode=None) -> None:
        ep = episode if episode is not None else self._pick_episode()
        scene = self._begin(ep)
        self.node = scene.node_at(ep.start_position)
        self.theta = int(ep.start_theta) % 360
        d0 = scene.geodesic_distance(self.node, self.goal)
        self.distance = d0
        self.stats = EpisodeStats(start_distance=d0)
        nodes = self._source_nodes(scene) if self.num_attackers else scene.nodes
        self.attackers = [self.heads.reset(self.attacker_rng, nodes, self.goal)
                          for _ in range(self.num_attackers)]
        for i, a in enumerate(self.attackers):
            self.applied[i] = (0, a.vol, a.cat)

    # --- exact resume -------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything that decides this env's future (plain ints/floats/dicts, safe for ``weights_only`` loading):
        the three RNG streams, the episode being played and its running stats, the agent and attacker poses."""
        if self.episode is None:
            raise RuntimeError("state_dict() before reset()")
        st = self.stats
        return {"rng": [g.bit_generator.state for g in (self.rng, self.attacker_rng, self.noise_rng)],
                "next_seq": self._next_seq, "episode_seq": getattr(self, "episode_seq", -1),
                "episode": self.source.episodes.index(self.episode), "node": self.node, "theta": self.theta,
                "stats": {"start_distance": st.start_distance, "path_length": st.path_length, "reward": st.reward,
                          "steps": st.steps, "collisions": st.collisions, "success": st.success},
                "distance": self.distance,
                "attackers": [[a.node, a.theta, a.vol, a.cat] for a in self.attackers],
                "applied": self.applied.tolist()}

    def load_state_dict(self, state: dict) -> None:
        for gen, rs in zip((self.rng, self.attacker_rng, self.noise_rng), state["rng"]):
            gen.bit_generator.state = rs
        self._next_seq = int(state["next_seq"])
        self._begin(self.source.episodes[int(state["episode"])])
        self.episode_seq = int(state["episode_seq"])
        self.node, self.theta, self.distance = int(state["node"]), int(state["theta"]), float(state["distance"])
        self.stats = EpisodeStats(**state["stats"])
        self.attackers = [AttackerState(*map(int, a)) for a in state["attackers"]]
        self.applied[...] = np.asarray(state["applied"], np.int64).reshape(self.applied.shape)

    # --- stepping -----------------------------------------------------------------------------------------------
    def step(self, action: int, attacker_action: np.ndarray | None = None) -> tuple[float, bool, bool]:
        """Apply the agent's and the attackers' actions simultaneously → (reward, done, truncated)."""
        action = int(action)
        if not 0 <= action < NUM_ACTIONS:
            raise ValueError(f"agent action {action} outside 0..3")
        st = self.stats
        st.steps += 1
        scene = self.scene
        node, theta, collided = move(scene, self.node, self.theta, action)
        if collided:
            st.collisions += 1
        if node != self.node:
            st.path_length += scene.euclidean_distance(self.node, node)
        self.node, self.theta = node, theta
        ready = self.source.ready
        for i, a in enumerate(self.attackers):
            act = None if attacker_action is None else attacker_action[i]
            pos, vol, cat = self.heads.choose(a, act, self.attacker_rng)
            node, a.theta, _ = move(scene, a.node, a.theta, pos)  # bodiless: never blocked by the agent
            if node != a.node and ready is not None and not ready(scene.name, node):
                node = a.node   # lazy tree: the new node's RIRs are not on disk yet (now queued): wait here
            a.node = node
            a.vol, a.cat = vol, cat
            self.applied[i] = (pos, vol, cat)
        d = scene.geodesic_distance(self.node, self.goal)
        reward = self.cfg.slack_reward + (self.distance - d) * self.cfg.distance_reward_scale
        self.distance = d
        stopped = action == STOP
        if stopped and self.node == self.goal:
            st.success = True
            reward += self.cfg.success_reward
        st.reward += reward
        truncated = not stopped and st.steps >= self.cfg.max_steps
        return float(reward), stopped or truncated, truncated

    def episode_metrics(self) -> dict:
        """Metrics of the episode just finished (paper appx. F): SPL, SSPL, success, reward, DTG, NDTG, ..."""
        st = self.stats
        out = {"env": self.env_index, "episode_id": self.episode.episode_id, "scene": self.episode.scene,
               "seq": getattr(self, "episode_seq", -1)}
        out.update(episode_metrics(st.success, st.start_distance, st.path_length, st.start_distance, self.distance,
                                   st.reward, st.steps, st.collisions))
        out["path_length"] = st.path_length
        out["start_distance"] = st.start_distance
        return out

    # --- observations -------------------------------------------------------------------------------------------
    def sources(self) -> list[Source]:
        az = (-self.theta) % 360
        name = self.scene.name
        out = [Source(name, self.goal, self.node, az, self.sound, 1.0, recurring=True)]
        out += [Source(name, a.node, self.node, az, a.cat, a.alpha) for a in self.attackers]
        return out

    def observe(self, out: dict[str, np.ndarray], k: int) -> None:
        """Write this env's observation into row ``k`` of the preallocated arrays in ``out``."""
        out["spectrogram"][k] = self.renderer.render(self.sources())
        self.observe_visual(out, k)

    def observe_visual(self, out: dict[str, np.ndarray], k: int) -> None:
        """The visual part of :meth:`observe` (a vector env renders every row's audio in one batched pass)."""
        if "depth" in out or "rgb" in out:
            if self.cfg.blind:
                for key in ("depth", "rgb"):
                    if key in out:
                        out[key][k] = 0
                return
            vis = self.scene.observation(self.node, self.theta)
            if "depth" in out:
                depth = np.asarray(vis["depth"], dtype=np.float32).reshape(out["depth"].shape[1:])
                if self.cfg.depth_noise_std > 0:
                    noisy = depth + self.noise_rng.normal(0.0, self.cfg.depth_noise_std, depth.shape)
                    out["depth"][k] = np.clip(noisy, 0.0, 1.0)
                else:
                    out["depth"][k] = depth
            if "rgb" in out:
                out["rgb"][k] = vis["rgb"]

    def visual_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Shapes of the visual observations, read from the current pose's pre-rendered view."""
        spec: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        if not (self.cfg.depth or self.cfg.rgb):
            return spec
        vis = self.scene.observation(self.node, self.theta)
        if self.cfg.depth:
            d = np.asarray(vis["depth"])
            spec["depth"] = (tuple(d.shape) if d.ndim == 3 else tuple(d.shape) + (1,), np.dtype(np.float32))
        if self.cfg.rgb:
            spec["rgb"] = (tuple(np.asarray(vis["rgb"]).shape), np.dtype(np.uint8))
        return spec
