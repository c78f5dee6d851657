"""gymnasium spaces of the observation and actions (shared by the gymnasium and PettingZoo wrappers)."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


def observation_space(obs_spec: dict[str, tuple[tuple[int, ...], np.dtype]]) -> spaces.Dict:
    out = {}
    for key, (shape, dtype) in obs_spec.items():
        if key == "rgb":
            out[key] = spaces.Box(0, 255, shape, np.uint8)
        elif key == "depth":
            out[key] = spaces.Box(0.0, 1.0, shape, np.float32)
        else:  # log1p of magnitudes: non-negative
            out[key] = spaces.Box(0.0, np.finfo(np.float32).max, shape, np.float32)
    return spaces.Dict(out)


def attacker_action_space(head_sizes: dict[str, int]) -> spaces.MultiDiscrete:
    return spaces.MultiDiscrete([head_sizes["pos"], head_sizes["vol"], head_sizes["cat"]])
