"""A trajectory chunk's arrays checked against the run's :class:`~.codec.ChunkSpec`: names, shapes, dtypes, action
indices within their heads, log-probs <= 0, masks in {0, 1}, finite floats, |reward| within the run's bound.
(Split from ``wire.py``, which calls :func:`validate_chunk` while decoding a chunk.)"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .codec import AGENT_ARRAYS, CHUNK_ARRAYS, ChunkSpec, WireError, finite, same_keys
from .codec import expect as expect_shape

if TYPE_CHECKING:
    from .wire import TrajectoryChunk


def _in_range(arr: np.ndarray, where: str, lo: int, hi: np.ndarray | int) -> None:
    if arr.size and (arr.min() < lo or (arr >= hi).any()):
        raise WireError("value_range", f"{where}: index outside [{lo}, {hi if np.isscalar(hi) else list(hi)})")


def validate_chunk(c: "TrajectoryChunk", spec: ChunkSpec | None) -> None:
    """Shapes/dtypes/ranges against ``spec``; without a spec only the schema's names and T/B consistency."""
    rewards = c.arrays.get("rewards")
    if rewards is None or rewards.ndim != 2:
        raise WireError("missing_field" if rewards is None else "shape", "arrays[rewards]: expected (T, B)")
    T, B = rewards.shape
    if T < 1 or B < 1:
        raise WireError("shape", f"rewards: empty chunk of shape {(T, B)}")
    if spec is None:
        same_keys(c.arrays, CHUNK_ARRAYS if "attacker_action" in c.arrays else AGENT_ARRAYS, "arrays")
        for name, arr in c.arrays.items():
            lead, dt = CHUNK_ARRAYS[name]
            if arr.shape[:2 if lead == "T" else 1] != ((T, B) if lead == "T" else (B,)) or arr.dtype != dt:
                raise WireError("shape", f"arrays[{name}]: shape {arr.shape} / {arr.dtype} does not fit (T, B)")
        for name, arr in c.obs.items():
            if arr.shape[:2] != (T + 1, B):
                raise WireError("shape", f"obs[{name}]: leading dims {arr.shape[:2]} != {(T + 1, B)}")
        return
    if T != spec.T:
        raise WireError("shape", f"chunk has T={T} steps but the run uses T={spec.T}")
    if B > spec.max_envs:
        raise WireError("shape", f"chunk has B={B} environments > max_envs={spec.max_envs}")
    same_keys(c.obs, spec.obs, "obs")
    for name, (shape, dtype) in spec.obs.items():
        expect_shape(c.obs[name], f"obs[{name}]", (T + 1, B, *shape), dtype)
    same_keys(c.arrays, spec.arrays(), "arrays")
    for name, (_, dtype) in spec.arrays().items():
        expect_shape(c.arrays[name], f"arrays[{name}]", spec.full_shape(name, B), dtype)
    a = c.arrays
    _in_range(a["agent_action"], "agent_action", 0, spec.agent_actions)
    if spec.num_attackers:
        sizes = np.asarray(spec.head_sizes)
        _in_range(a["attacker_action"], "attacker_action", 0, sizes)
        _in_range(a["attacker_prev_action"], "attacker_prev_action", -1, sizes)
    for name in ("agent_logp", "attacker_logp"):
        lp = a.get(name)
        if lp is not None and lp.size and lp.max() > 1e-4:
            raise WireError("value_range", f"{name}: positive log-probability")
    if a["masks"].size and not np.isin(a["masks"], (0.0, 1.0)).all():
        raise WireError("value_range", "masks: values other than 0 and 1")
    if spec.check_finite:
        for group, where in ((c.arrays, "arrays"), (c.obs, "obs")):
            for name, arr in group.items():
                finite(arr, f"{where}[{name}]")
    if spec.reward_bound is not None and rewards.size and float(np.abs(rewards).max()) > spec.reward_bound:
        raise WireError("value_range", f"rewards: |r| = {float(np.abs(rewards).max()):.3g} exceeds the run's bound "
                                       f"{spec.reward_bound:g}")
