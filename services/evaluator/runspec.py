"""What the evaluator needs to know about the run: its configuration (from the learner's ``config`` queryable, or
failing that the variant in ``Weights.meta``) and the networks built for it."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import torch

from saavn_common.bus.weights import load_arrays
from saavn_common.bus.wire import Weights, WireError
from saavn_common.errors import ConfigError
from saavn_common.rl.actor import Models, build_models
from saavn_common.run_config import ClusterConfig, config_from_json
from saavn_common.rl.variants import Variant, parse_variant

log = logging.getLogger(__name__)


@dataclass
class RunSpec:
    cfg: ClusterConfig
    variant: Variant

    @classmethod
    def from_config(cls, cfg: ClusterConfig) -> "RunSpec":
        return cls(cfg, parse_variant(cfg.variant))

    @classmethod
    def from_meta(cls, meta: dict) -> "RunSpec":
        """Fallback for a learner that serves no config: ``meta['config']`` (ClusterConfig JSON) or
        ``meta['variant']`` plus optional ``meta['model']`` / ``meta['env']`` JSON strings."""
        if isinstance(meta.get("config"), str):
            return cls.from_config(config_from_json(meta["config"]))
        if not isinstance(meta.get("variant"), str):
            raise ConfigError("the weights carry no run configuration (meta 'config' or 'variant') and the learner "
                              "serves none on its config queryable")
        data: dict = {"variant": meta["variant"]}
        for key in ("model", "env", "ppo"):
            if isinstance(meta.get(key), str):
                data[key] = json.loads(meta[key])
        for key in ("num_attackers", "dataset", "train_split", "seed"):
            if key in meta and meta[key] is not None:
                data[key] = meta[key]
        return cls.from_config(config_from_json(json.dumps(data)))

    def default_split(self, available: list[str]) -> str:
        """The validation split matching the training split (train_telephone -> val_telephone)."""
        train = self.cfg.train_split
        cand = "val_" + train.split("_", 1)[1] if train.startswith("train_") else ""
        for split in (cand, "val_telephone", self.cfg.eval_split):
            if split and split in available:
                return split
        raise ConfigError(f"no validation split for {train!r} in the data (has: {', '.join(available)}); "
                          "name one with --split")


def needs_attacker(spec: RunSpec) -> bool:
    return bool(spec.variant.learned_heads)


def build_nets(spec: RunSpec, probe_venv, device: torch.device) -> Models:
    """Agent (+ attacker when the variant learns heads) shaped like the learner's, from a probe env of the
    'learned' setting (or the clean one)."""
    return build_models(probe_venv, spec.cfg.model, device)


def load_weights(models: Models, weights: Weights) -> None:
    """Copy a version into the nets; WireError when the tensors do not fit (another architecture)."""
    if "agent" not in weights.tensors:
        raise WireError("missing_field", "weights carry no 'agent' network")
    load_arrays(models.agent, weights.tensors["agent"])
    if models.attacker is not None:
        if "attacker" not in weights.tensors:
            raise WireError("missing_field", "the variant learns attacker heads but the weights carry no 'attacker'")
        load_arrays(models.attacker, weights.tensors["attacker"])


def weights_steps(weights: Weights) -> int:
    """Environment steps trained when this version was published, from meta (-1 when the learner omits it)."""
    for key in ("steps", "steps_trained", "env_steps"):
        v = weights.meta.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return int(v)
    return -1
