"""Checkpoints shared by the local trainer and the distributed learner: networks + optimiser + every RNG, written
atomically (a crash mid-write leaves the previous checkpoint intact)."""

from __future__ import annotations

import os
import random
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..atomic import atomic_open
from ..errors import UserError


def rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)},
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    n = rng["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def plain(x):
    """Tensors and plain containers only (what ``torch.load(weights_only=True)`` accepts): numpy scalars become
    Python numbers, numpy arrays tensors."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, list):
        return [plain(v) for v in x]
    if isinstance(x, tuple):
        return tuple(plain(v) for v in x)
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, np.generic):
        return x.item()
    return x


def model_state(agent: nn.Module, attacker: nn.Module | None, learner) -> dict:
    """Networks and the PPO learner (optimisers) as one dict."""
    return {"agent": agent.state_dict(), "attacker": attacker.state_dict() if attacker is not None else None,
            "learner": learner.state_dict()}


def load_model_state(st: dict, agent: nn.Module, attacker: nn.Module | None, learner) -> None:
    agent.load_state_dict(st["agent"])
    if attacker is not None:
        attacker.load_state_dict(st["attacker"])
    learner.load_state_dict(st["learner"])


def training_state(agent: nn.Module, attacker: nn.Module | None, learner, *, step: int, update: int,
                   episodes, config: dict, rng: dict, **extra) -> dict:
    """What both trainers checkpoint: nets, optimisers, counters, the recent training episodes, config, RNG."""
    return {**model_state(agent, attacker, learner), "step": step, "update": update, "episodes": list(episodes),
            "config": config, "rng": rng, **extra}


def restore_training(st: dict, agent: nn.Module, attacker: nn.Module | None, learner, curve, window: int
                     ) -> tuple[int, int, deque]:
    """Load :func:`training_state` back (and the curve up to its update) → (step, update, recent episodes)."""
    load_model_state(st, agent, attacker, learner)
    update = int(st["update"])
    curve.start(update, st.get("curve"))
    set_rng_state(st["rng"])
    return int(st["step"]), update, deque(st["episodes"], maxlen=window)


def keep_checkpoint(run_dir: Path, version: int, keep_max: int) -> Path:
    """Keep the current ``checkpoint.pt`` as ``checkpoints/v<version>.pt`` (a hard link where possible), and only the
    newest ``keep_max`` of those."""
    kept = Path(run_dir) / "checkpoints"
    kept.mkdir(exist_ok=True)
    dest = kept / f"v{version}.pt"
    if not dest.exists():
        try:
            os.link(Path(run_dir) / "checkpoint.pt", dest)
        except OSError:
            shutil.copy2(Path(run_dir) / "checkpoint.pt", dest)
    old = sorted(kept.glob("v*.pt"), key=lambda p: int(p.stem[1:]) if p.stem[1:].isdigit() else -1)
    for p in old[:-keep_max]:
        p.unlink(missing_ok=True)
    return dest


def write_checkpoint(path: Path, state: dict) -> None:
    with atomic_open(path, "wb") as fh:
        torch.save(plain(state), fh)


def read_checkpoint(path: Path, device: torch.device) -> dict:
    """Load with ``weights_only=True``: a checkpoint is data (tensors, numbers, strings, containers), so one from
    elsewhere cannot run code; anything else is refused with one line."""
    try:
        st = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise UserError(f"no checkpoint at {path}") from None
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for what is not one
        raise UserError(f"cannot read checkpoint {path}: not a saavn checkpoint, damaged, or holding objects other "
                        f"than tensors and plain data ({type(exc).__name__})") from None
    if not isinstance(st, dict) or "agent" not in st:
        raise UserError(f"cannot read checkpoint {path}: not a saavn checkpoint (no agent weights)")
    return st
