"""Configuration of a distributed run: the local trainer's settings plus the learner's batching and lag policy.

The learner resolves one :class:`ClusterConfig` (preset ← ``--config`` file ← ``--set``) and serves it on the bus,
so stateless workers and evaluators build the same environments and networks from it
(``--set dist.chunks_per_update=4``, ``--set ppo.lr=5e-4`` ...).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from ..config import from_dict
from ..errors import ConfigError
from .train_local import TrainConfig, build_config


@dataclass
class DistConfig:
    """How the distributed learner turns trajectory chunks into PPO updates."""

    chunks_per_update: int = 2
    """trajectory chunks (one worker's T steps of its K envs each) per PPO update: the paper's synchronous
    semantics with the chunks of all workers in one batch (saavn up sets it to --workers)."""
    max_policy_lag: int = 1
    """largest accepted (learner version − chunk policy version); older chunks are handled by stale_chunks."""
    stale_chunks: Literal["drop", "correct"] = "drop"
    """chunks over max_policy_lag: drop them, or keep them with their values and bootstraps re-estimated by the
    current critics (the PPO ratio against the logged behaviour log-probs is the policy's importance weight)."""
    worker_chunks_per_version: int = 2
    """most chunks a worker samples with one policy version before it waits for newer weights (0 = never wait).
    With max_policy_lag 1 the default 2 keeps workers sampling while the learner updates (the second chunk is
    used at lag 1) without burning the shared CPU on chunks that would arrive too stale and be dropped."""
    envs_per_worker: int = 0
    """environments K of a worker started without --num-envs. 0 = num_envs // chunks_per_update, so that one
    update consumes num_envs × T steps from chunks_per_update workers: the local trainer's batch (8 envs locally
    = 2 workers × 4 under `saavn up`)."""
    queue_chunks: int = 64
    """bound of the queue between the bus callback and the update thread; a full queue drops (and counts) chunks."""
    ckpt_every: int = 20
    """updates between atomic checkpoints (one is also written on SIGTERM/stop and at the end)."""
    heartbeat_s: float = 1.0
    """seconds between heartbeats of every service."""
    worker_timeout_s: float = 10.0
    """a worker without a heartbeat for this long no longer counts as alive."""

    _ranges: ClassVar[dict[str, tuple]] = {"chunks_per_update": (1, 4096), "max_policy_lag": (0, 1_000_000),
                                           "worker_chunks_per_version": (0, 1_000_000), "envs_per_worker": (0, 1024),
                                           "queue_chunks": (1, 100_000), "ckpt_every": (1, None),
                                           "heartbeat_s": (0.05, 60.0), "worker_timeout_s": (0.1, 3600.0)}


@dataclass
class ClusterConfig(TrainConfig):
    """A distributed run: TrainConfig (variant, nets, PPO, env; ``num_envs`` is the default K per worker) + dist."""

    dist: DistConfig = field(default_factory=DistConfig)
    """the distributed learner's batching and stale-chunk policy (see DistConfig)."""

    def worker_envs(self) -> int:
        """K of a worker that was not given --num-envs (see DistConfig.envs_per_worker)."""
        return self.dist.envs_per_worker or max(1, self.num_envs // self.dist.chunks_per_update)


def build_cluster_config(preset: str, variant: str, steps: int, overrides: list[str] | None = None, seed: int = 0,
                         device: str = "auto", num_envs: int | None = None,
                         config_file: str | Path | None = None) -> ClusterConfig:
    return build_config(preset, variant, steps, list(overrides or []), seed, device, num_envs, cls=ClusterConfig,
                        config_file=config_file)


def config_from_json(text: str) -> ClusterConfig:
    """The config a learner served (JSON of ``to_dict(ClusterConfig)``); ConfigError when it does not fit."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"run config is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError("run config must be a JSON object")
    return from_dict(ClusterConfig, data)
