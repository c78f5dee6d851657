"""The learner's run directory at start: temp files of a killed writer removed, the checkpoint resumed (or a new
run begun), the run's config written, and the evaluator's ``best.*`` of a lost stretch moved aside.

Why the last one: a learner killed before its next checkpoint restarts from an older version (or from 0 when it
had none), and the versions after it are trained again — different weights under the same numbers. A
``eval/best.json`` / ``checkpoints/best.pt`` naming one of those numbers would then claim a version of the new
life that it is not; it is renamed with the epoch that produced it (``best.lost-e<epoch>.json`` / ``.pt``), kept for
the record, and the evaluator starts the new life's best from scratch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from saavn_common.atomic import atomic_write_text, remove_stale_temps
from saavn_common.config import to_dict
from saavn_common.errors import UserError
from saavn_common.rl.checkpoint import read_checkpoint, restore_training

if TYPE_CHECKING:
    from .learner import Learner

log = logging.getLogger("saavn.learner")


def set_aside_lost_best(out: Path, resumed_version: int | None) -> list[Path]:
    """Rename the evaluator's best of versions this life will train again (above ``resumed_version``; None: no
    checkpoint, so every version is new) → the new paths."""
    best_json, best_pt = out / "eval" / "best.json", out / "checkpoints" / "best.pt"
    try:
        best = json.loads(best_json.read_text())
        version, epoch = int(best["version"]), int(best.get("epoch", 0))
    except FileNotFoundError:
        return []
    except (OSError, ValueError, KeyError, TypeError):
        version, epoch = 1 << 62, 0  # unreadable: cannot vouch for it either
    if resumed_version is not None and version <= resumed_version:
        return []  # weights this life descends from: still true
    moved = []
    for path in (best_json, best_pt):
        if path.exists():
            dest = path.with_name(f"{path.stem}.lost-e{epoch}{path.suffix}")
            os.replace(path, dest)
            moved.append(dest)
    log.warning("eval/best.json named v%d of a lost stretch (resumed at %s): moved aside as %s", version,
                "no checkpoint" if resumed_version is None else f"v{resumed_version}",
                ", ".join(p.name for p in moved))
    return moved


def open_run_dir(ln: "Learner", resume: bool) -> None:
    """Resume ``ln`` from ``checkpoint.pt`` (``--resume``), or start a new run; then write ``config.json``."""
    out = ln.out
    out.mkdir(parents=True, exist_ok=True)
    stale = remove_stale_temps(out, ("checkpoint.pt", "curve.jsonl", "learning_curve.png", "config.json"))
    if stale:
        log.info("removed %d temp file(s) a killed learner left in %s", stale, out)
    ckpt = out / "checkpoint.pt"
    if resume and ckpt.is_file():
        st = read_checkpoint(ckpt, ln.device)
        ln.step, ln.update, ln.episodes = restore_training(st, ln.agent, ln.attacker, ln.ppo, ln.log, ln.cfg.window)
        ln.version, ln.epoch = int(st["version"]), max(int(st.get("epoch", 0)) + 1, ln.epoch)
        log.info("resumed %s at version %d, step %d (epoch %d)", out, ln.version, ln.step, ln.epoch)
        set_aside_lost_best(out, ln.version)
    elif ckpt.exists() and not resume:
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    else:
        if resume:
            log.info("--resume: no checkpoint in %s yet, starting a new run", out)
        ln.log.start(None)
        set_aside_lost_best(out, None)
        if ln.cfg.init_agent:
            start_from_agent(ln, Path(ln.cfg.init_agent))
    atomic_write_text(out / "config.json", json.dumps(to_dict(ln.cfg), indent=1))


def start_from_agent(ln: "Learner", path: Path) -> dict:
    """A new run whose agent is a trained agent's weights (``init_agent``): the attacker (new) joins at that agent's
    step and version, which the run counts on from; ``init_agent.json`` records which weights (SHA-256) they were.

    The PPO update counter stays 0, so the start weights go out as update 0: the evaluator scores them (the curve's
    first point repeats the source's validation score) but never keeps them as this run's best."""
    st = read_checkpoint(path, ln.device)
    try:
        ln.agent.load_state_dict(st["agent"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1].strip()
        raise UserError(f"init_agent {path}: its agent does not fit this run's model ({first})") from None
    best = st.get("best") or {}
    ln.step = int(best.get("steps", st.get("step", 0)))
    ln.version = int(best.get("version", st.get("version", 0)))
    if ln.step >= ln.cfg.steps:
        raise UserError(f"init_agent {path} is at step {ln.step}, not below the run's budget of {ln.cfg.steps} steps")
    ln.ppo.total_updates = max(1, (ln.cfg.steps - ln.step) // ln.per_update)  # lr_anneal: this run's own updates
    record = {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "step": ln.step,
              "version": ln.version, "best": best}
    atomic_write_text(ln.out / "init_agent.json", json.dumps(record, indent=1))
    log.info("agent from %s (step %d, v%d); the attacker joins it here", path, ln.step, ln.version)
    return record
