"""Checkpoints shared by the local trainer and the distributed learner: networks + optimiser + every RNG, written
atomically (a crash mid-write leaves the previous checkpoint intact)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..atomic import atomic_open
from ..errors import UserError


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def model_state(agent: nn.Module, attacker: nn.Module | None, learner) -> dict:
    """Networks and the PPO learner (optimisers) as one dict."""
    return {"agent": agent.state_dict(), "attacker": attacker.state_dict() if attacker is not None else None,
            "learner": learner.state_dict()}


def load_model_state(st: dict, agent: nn.Module, attacker: nn.Module | None, learner) -> None:
    agent.load_state_dict(st["agent"])
    if attacker is not None:
        attacker.load_state_dict(st["attacker"])
    learner.load_state_dict(st["learner"])


def write_checkpoint(path: Path, state: dict) -> None:
    with atomic_open(path, "wb") as fh:
        torch.save(state, fh)


def read_checkpoint(path: Path, device: torch.device) -> dict:
    try:
        return torch.load(path, map_location=device, weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise UserError(f"cannot read checkpoint {path}: {exc}") from None
