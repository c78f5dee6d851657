"""The learning curve of a run (one row per update), shared by the local trainer and the learner service.

Rows are appended to ``RUN_DIR/curve.jsonl`` as they happen (never rewritten whole: a week-long run grows it by a
line per update) and kept out of the checkpoint; a resumed run keeps the rows up to its checkpoint's update (a
killed run may have appended a few beyond it). The PNG is redrawn from at most ``plot_points`` rows.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..plots import plot_curve
from ..tensorboard_log import RunBoard
from .update_stats import UpdateStats

log = logging.getLogger(__name__)

CURVE_FILE = "curve.jsonl"
LEGACY_FILE = "curve.json"  # a JSON list, written before curve.jsonl


def read_curve(run_dir: str | os.PathLike) -> list[dict]:
    """The rows of a run directory's curve (``curve.jsonl``, else a legacy ``curve.json``); a torn last line of a
    killed writer is skipped."""
    d = Path(run_dir)
    rows: list[dict] = []
    try:
        text = (d / CURVE_FILE).read_text()
    except FileNotFoundError:
        try:
            return [_current(r) for r in json.loads((d / LEGACY_FILE).read_text())]
        except (OSError, ValueError):
            return []
    for line in text.splitlines():
        try:
            rows.append(_current(json.loads(line)))
        except ValueError:
            continue
    return rows


def update_row(step: int, update: int, episodes, stats: UpdateStats, **extra) -> dict:
    """One curve row: counters, ``extra`` (steps/s, version, ...), the mean return (``r_mean``, the name it has in
    every table), SR and SPL of the recent training episodes and the update's loss, entropy, KL and clip fraction."""
    eps = list(episodes)
    mean = lambda k: float(np.mean([e[k] for e in eps])) if eps else float("nan")  # noqa: E731
    return {"step": step, "update": update, **extra, "r_mean": mean("reward"), "success": mean("success"),
            "spl": mean("spl"), "episodes": len(eps),
            **{k: v for k, v in stats.flat().items()
               if k == "lr" or k.endswith(("loss", "entropy", "approx_kl", "clipfrac", "audio_live"))}}


def _current(row: dict) -> dict:
    """A row as written now: rows written before the rename carry the mean return as ``return``."""
    if "return" in row and "r_mean" not in row:
        row["r_mean"] = row.pop("return")
    return row


class Curve:
    def __init__(self, out: str | os.PathLike, title: str, plot_points: int = 2000) -> None:
        self.path = Path(out) / CURVE_FILE
        self.png = Path(out) / "learning_curve.png"
        self.title, self.plot_points = title, plot_points
        self.rows: list[dict] = []
        # every row also goes to TensorBoard (RUN_DIR/tensorboard/train): the learner and the local trainer alike
        self.board = RunBoard(out, "train")

    def start(self, resume_update: int | None, legacy_rows: list[dict] | None = None) -> None:
        """A fresh run (``None``: an old file is replaced) or a resumed one at ``resume_update``."""
        if resume_update is None:
            self.rows = []
            atomic_write_text(self.path, "")
            return
        rows = read_curve(self.path.parent) or [_current(dict(r)) for r in legacy_rows or []]
        self.rows = [r for r in rows if int(r.get("update", 0)) <= resume_update]
        if len(self.rows) != len(rows) or not self.path.is_file():
            atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.rows))

    def append(self, row: dict) -> None:
        self.rows.append(row)
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        self.board.training_row(row)

    def plot(self) -> None:
        self.board.flush()  # at each checkpoint: what the curve PNG shows, TensorBoard has on disk too
        step = max(1, len(self.rows) // self.plot_points)
        plot_curve(self.rows[::step] + ([self.rows[-1]] if self.rows and (len(self.rows) - 1) % step else []),
                   self.png, self.title)
