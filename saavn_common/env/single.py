"""One environment with its own renderer, returning unbatched observations (base of the gym/PettingZoo wrappers)."""

from __future__ import annotations

import numpy as np

from .audio import AudioRenderer
from .config import EnvConfig
from .sim import NUM_ACTIONS, EnvSource, NavSim


class SingleEnv:
    def __init__(self, data, split: str | None, cfg: EnvConfig | None = None, seed: int = 0) -> None:
        self.cfg = cfg or EnvConfig()
        self.source = data if isinstance(data, EnvSource) else EnvSource.from_data(data, split)
        self.renderer = AudioRenderer(self.source.scene, self.source.sounds, self.source.sample_rate,
                                      cache_bytes=self.cfg.audio_cache_mb << 20, audio=self.cfg.audio)
        self.sim = NavSim(self.source, self.cfg, self.renderer, seed=seed)
        self.sim.reset()
        self.obs_spec = dict(self.sim.visual_shapes())
        self.obs_spec["spectrogram"] = (self.renderer.shape, np.dtype(np.float32))
        self.sim.seed(seed)
        heads = self.sim.heads
        self.head_sizes = {"pos": NUM_ACTIONS, "vol": heads.num_volumes, "cat": heads.num_categories}

    def observe(self) -> dict[str, np.ndarray]:
        buf = {k: np.empty((1,) + shape, dtype) for k, (shape, dtype) in self.obs_spec.items()}
        self.sim.observe(buf, 0)
        return {k: v[0] for k, v in buf.items()}
