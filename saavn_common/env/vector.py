"""K environments in one process with auto-reset, returning stacked numpy arrays (what a sim worker steps)."""

from __future__ import annotations

import numpy as np

from .audio import AudioRenderer
from .config import EnvConfig
from .sim import NUM_ACTIONS, EnvSource, NavSim


class VectorEnv:
    """``num_envs`` copies of the two-player game sharing one audio cache.

    ``step(agent_action (K,), attacker_action (K, N, 3) | None)`` → ``(obs, reward, done, info)``: obs is a dict of
    ``(K, ...)`` arrays (fresh each step, safe to keep), reward float32 (K,) for the agent (the attackers get
    ``-reward``), done bool (K,). A finished env is reset at once and its row of ``obs`` is the first observation of
    the next episode; ``info["episodes"]`` lists the metric dicts of the episodes that finished in this step,
    ``info["truncated"]`` (K,) marks those ended by the step limit rather than STOP, ``info["attacker_applied"]``
    (K, N, 3) holds the (motion, volume index, category index) each attacker actually applied and
    ``info["attacker_taken"]`` the same step in the heads' action spaces (the PPO action: a slide 0..2 for a sliding
    ``slide_head='step'`` volume head, an index into the category head's sounds).
    """

    def __init__(self, data, split: str | None, num_envs: int = 1, cfg: EnvConfig | None = None,
                 seed: int = 0, rir_index=None) -> None:
        """``rir_index``: None = use ``<data root>/rir_spectra/<dataset>`` when ``saavn env rir-index`` made one,
        False = never, or a :class:`~saavn_common.env.rir_index.RirSpectraIndex` (results are the same either way)."""
        self.cfg = cfg or EnvConfig()
        self.source = data if isinstance(data, EnvSource) else EnvSource.from_data(data, split)
        self.num_envs = int(num_envs)
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if rir_index is None and not isinstance(data, EnvSource):
            from .rir_index import RirSpectraIndex

            rir_index = RirSpectraIndex.for_data(data)
        self.renderer = AudioRenderer(self.source.scene, self.source.sounds, self.source.sample_rate,
                                      cache_bytes=self.cfg.audio_cache_mb << 20, rir_index=rir_index or None,
                                      batch_max=max(1, self.cfg.render_batch), audio=self.cfg.audio)
        self.batched = self.cfg.render_batch > 0
        self.sims = [NavSim(self.source, self.cfg, self.renderer, seed=seed * 100_003 + k, env_index=k,
                            num_envs=self.num_envs) for k in range(self.num_envs)]
        self.num_attackers = self.cfg.num_attackers
        heads = self.sims[0].heads
        # the attacker heads' action spaces: 11 levels or 3 slides (AttackerConfig.slide_head), the head's sounds
        self.head_sizes = {"pos": NUM_ACTIONS, "vol": heads.num_volumes, "cat": heads.num_categories}
        self.learned_heads: list[tuple[str, ...]] = [heads.learned for _ in range(self.num_attackers)]
        self.cat_allowed = heads.allowed.copy()
        self.num_actions = NUM_ACTIONS
        # shapes come from the first episode's scene (all scenes of a dataset share the sensor resolution)
        probe = self.sims[0]
        probe.reset()
        self.obs_spec: dict[str, tuple[tuple[int, ...], np.dtype]] = dict(probe.visual_shapes())
        self.obs_spec["spectrogram"] = (self.renderer.shape, np.dtype(np.float32))
        probe.seed(seed * 100_003)  # the probe must not shift the episode sequence or the random stream
        self._started = False

    def _alloc(self) -> dict[str, np.ndarray]:
        return {k: np.empty((self.num_envs,) + shape, dtype) for k, (shape, dtype) in self.obs_spec.items()}

    def _observe_batched(self, obs: dict[str, np.ndarray]) -> None:
        """Batched path: every row's visuals, then all rows' audio in one rendering pass."""
        sources = []
        for k, sim in enumerate(self.sims):
            sources.append(sim.sources())
            sim.observe_visual(obs, k)
        self.renderer.render_batch(sources, obs["spectrogram"])

    def seed(self, seed: int) -> None:
        for k, sim in enumerate(self.sims):
            sim.seed(seed * 100_003 + k)

    def reset(self) -> dict[str, np.ndarray]:
        obs = self._alloc()
        for k, sim in enumerate(self.sims):
            sim.reset()
            if not self.batched:
                sim.observe(obs, k)
        if self.batched:
            self._observe_batched(obs)
        self._started = True
        return obs

    def state_dict(self) -> dict:
        """Per-env simulator state (see :meth:`NavSim.state_dict`); the observations are the caller's to keep."""
        if not self._started:
            raise RuntimeError("call reset() before state_dict()")
        return {"sims": [sim.state_dict() for sim in self.sims]}

    def load_state_dict(self, state: dict) -> None:
        """Continue exactly where :meth:`state_dict` was taken (same data, split, num_envs and env config)."""
        if len(state["sims"]) != self.num_envs:
            raise ValueError(f"env state holds {len(state['sims'])} envs, this vector env has {self.num_envs}")
        for sim, st in zip(self.sims, state["sims"]):
            sim.load_state_dict(st)
        self._started = True

    def attacker_state(self) -> np.ndarray:
        """(K, N, 4) int64: node, theta, volume index, category index of every attacker now."""
        out = np.zeros((self.num_envs, self.num_attackers, 4), np.int64)
        for k, sim in enumerate(self.sims):
            for i, a in enumerate(sim.attackers):
                out[k, i] = (a.node, a.theta, a.vol, a.cat)
        return out

    def step(self, agent_action, attacker_action=None):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        agent_action = np.asarray(agent_action, dtype=np.int64).reshape(self.num_envs)
        if attacker_action is not None:
            attacker_action = np.asarray(attacker_action, dtype=np.int64).reshape(
                self.num_envs, self.num_attackers, 3)
        obs = self._alloc()
        reward = np.empty(self.num_envs, np.float32)
        done = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        applied = np.empty((self.num_envs, self.num_attackers, 3), np.int64)
        taken = np.empty((self.num_envs, self.num_attackers, 3), np.int64)
        episodes: list[dict] = []
        for k, sim in enumerate(self.sims):
            r, d, t = sim.step(agent_action[k], None if attacker_action is None else attacker_action[k])
            reward[k], done[k], truncated[k] = r, d, t
            applied[k] = sim.applied
            for i, a in enumerate(sim.attackers):
                taken[k, i] = a.taken
            if d:
                episodes.append(sim.episode_metrics())
                sim.reset()
            if not self.batched:
                sim.observe(obs, k)
        if self.batched:
            self._observe_batched(obs)
        return obs, reward, done, {"attacker_applied": applied, "attacker_taken": taken, "episodes": episodes,
                                   "truncated": truncated}

    def on_goal(self) -> np.ndarray:
        """(K,) bool: the agent stands on its goal node (for the random baseline's perfect stopping)."""
        return np.array([sim.node == sim.goal for sim in self.sims])

    def close(self) -> None:
        self.sims.clear()
