"""The learner's run directory at start: temp files of a killed writer removed, the checkpoint resumed (or a new
run begun), the run's config written, and the evaluator's ``best.*`` of a lost stretch moved aside.

Why the last one: a learner killed before its next checkpoint restarts from an older version (or from 0 when it
had none), and the versions after it are trained again — different weights under the same numbers. A
``eval/best.json`` / ``checkpoints/best.pt`` naming one of those numbers would then claim a version of the new
life that it is not; it is renamed with the epoch that produced it (``best.lost-e<epoch>.json`` / ``.pt``), kept for
the record, and the evaluator starts the new life's best from scratch.
"""

from __future__ import annotations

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
    atomic_write_text(out / "config.json", json.dumps(to_dict(ln.cfg), indent=1))
