"""What the evaluator needs to know about the run: its configuration (from the learner's ``config`` queryable) and
the networks built for it."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from saavn_common.bus.wire import Weights, WireError
from saavn_common.errors import ConfigError
from saavn_common.rl.actor import Models, build_models
from saavn_common.rl.networks import load_arrays
from saavn_common.run_config import ClusterConfig
from saavn_common.rl.variants import Variant, parse_variant

log = logging.getLogger(__name__)


@dataclass
class RunSpec:
    cfg: ClusterConfig
    variant: Variant

    @classmethod
    def from_config(cls, cfg: ClusterConfig) -> "RunSpec":
        return cls(cfg, parse_variant(cfg.variant))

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
