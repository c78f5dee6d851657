"""TensorBoard event files of a run, beside curve.jsonl: ``RUN_DIR/tensorboard/<writer>/events.out.tfevents.*``.

Writers: ``train`` (one scalar set per PPO update, from the curve row the learner service and ``saavn train
--local`` both append: losses, KL, clip fraction, entropy per player/head, learning rate, training SR/SPL/return,
steps/s, policy lag) and ``eval`` (the evaluator: every metric of every evaluated env and split, per version, at
the version's environment step). Researchers in this field read runs in TensorBoard (habitat-lab, SoundSpaces,
Sample Factory write the same files), so it is on by default; ``SAAVN_TENSORBOARD=0`` turns it off.

The writer is torch's ``torch.utils.tensorboard.SummaryWriter`` (the ``tensorboard`` package does the encoding);
a run that cannot write its events (no package, a read-only directory) logs one warning and trains on.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any, Mapping

log = logging.getLogger(__name__)

TB_DIR = "tensorboard"
OFF_VAR = "SAAVN_TENSORBOARD"
# curve-row keys that are counters or bookkeeping, not scalars worth a chart of their own
_SKIP = frozenset({"step", "update", "episodes", "time", "t"})
# curve-row scalar -> tag (TensorBoard groups a tag by its first path component)
_RENAME = {"r_mean": "train/r_mean", "success": "train/success_rate", "spl": "train/spl",
           "steps_per_s": "perf/steps_per_s", "update_seconds": "perf/update_seconds", "lag": "dist/policy_lag",
           "version": "dist/weights_version", "loss": "loss/total", "lr": "optim/lr"}


def enabled() -> bool:
    return os.environ.get(OFF_VAR, "1").strip().lower() not in ("0", "false", "no", "off")


def board_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / TB_DIR


def open_hint(run_dir: str | os.PathLike) -> str:
    """The one command that shows a run's curves (loopback only: the event files may hold unpublished results)."""
    return f"tensorboard --logdir {board_dir(run_dir)} --host 127.0.0.1 --port 6006   # then http://127.0.0.1:6006"


def row_tag(key: str) -> str:
    """``agent/policy_loss`` -> ``policy_loss/agent`` (one chart group per quantity, a line per player/head)."""
    if key in _RENAME:
        return _RENAME[key]
    if "/" in key:
        who, what = key.split("/", 1)
        return f"{what}/{who}"
    return f"train/{key}"


def _finite(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


class RunBoard:
    """One writer under ``RUN_DIR/tensorboard/<name>``, opened on first use (a resumed run adds an event file next
    to the earlier ones; TensorBoard merges them by step)."""

    def __init__(self, run_dir: str | os.PathLike, name: str, flush_secs: int = 30) -> None:
        self.dir = board_dir(run_dir) / name
        self.flush_secs = flush_secs
        self._writer = None
        self._failed = not enabled()

    def _w(self):
        if self._writer is None and not self._failed:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(log_dir=str(self.dir), flush_secs=self.flush_secs)
            except Exception as exc:  # ImportError (no tensorboard) or OSError: curves still go to curve.jsonl
                self._failed = True
                log.warning("TensorBoard events off for %s: %s", self.dir, exc)
        return self._writer

    def scalars(self, step: int, values: Mapping[str, Any]) -> None:
        w = self._w()
        if w is None:
            return
        for tag, v in values.items():
            if (f := _finite(v)) is not None:  # a NaN point would break TensorBoard's smoothing of the whole line
                w.add_scalar(tag, f, global_step=int(step))

    def training_row(self, row: Mapping[str, Any]) -> None:
        """One curve row (rl/curve.py:update_row) at its environment step."""
        self.scalars(int(row.get("step", 0)), {row_tag(k): v for k, v in row.items() if k not in _SKIP})

    def eval_result(self, split: str, env: str, steps: int, version: int, metrics: Mapping[str, Any]) -> None:
        """One evaluated env of one version: ``eval_<split>/<env>/<metric>`` at the version's environment step."""
        if steps < 0:  # the random baseline's rows have no training step
            return
        self.scalars(steps, {**{f"eval_{split}/{env}/{k}": v for k, v in metrics.items()},
                             f"eval_{split}/policy_version": version})

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
