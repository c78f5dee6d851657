"""Evaluation result rows and their files: ``RUN_DIR/eval/results.jsonl`` and ``results.csv``.

One row per (policy version, split, environment). Both files are rewritten whole through temp file + fsync +
rename after every evaluation, so a crash leaves the previous complete version, never a torn row. A restarted
evaluator loads the JSONL and keeps appending (the files stay small: a row per env per evaluated version).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

from saavn_common.atomic import atomic_write_text
from saavn_common.env.metrics import REGISTRY

log = logging.getLogger(__name__)

# aggregate() key -> row/EvalResult key (R_mean is the paper's name for the mean episode reward)
METRIC_KEYS = {m.name: m.key for m in REGISTRY}


@dataclass
class ResultRow:
    run_id: str
    policy_version: int
    split: str
    env: str
    episodes: int
    metrics: dict[str, float]
    """mean and standard error per metric: spl, spl_se, success, success_se, r_mean, r_mean_se, sspl, ..."""
    variant: str = ""
    steps: int = -1
    """environment steps the learner had trained when it published this version (-1 unknown)."""
    duration_s: float = 0.0
    time: float = field(default_factory=time.time)

    @classmethod
    def from_aggregate(cls, agg: Mapping[str, Any], **kw: Any) -> "ResultRow":
        """From ``env.metrics.aggregate`` output ({metric: {mean, se}}, episodes: {n})."""
        metrics: dict[str, float] = {}
        for src, dst in METRIC_KEYS.items():
            if src in agg:
                metrics[dst] = float(agg[src]["mean"])
                metrics[dst + "_se"] = float(agg[src]["se"])
        return cls(episodes=int(agg.get("episodes", {}).get("n", 0)), metrics=metrics, **kw)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["metrics"] = {k: (v if math.isfinite(v) else None) for k, v in self.metrics.items()}
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "ResultRow":
        metrics = {k: (float("nan") if v is None else float(v)) for k, v in dict(d["metrics"]).items()}
        return cls(run_id=str(d["run_id"]), policy_version=int(d["policy_version"]), split=str(d["split"]),
                   env=str(d["env"]), episodes=int(d["episodes"]), metrics=metrics, variant=str(d.get("variant", "")),
                   steps=int(d.get("steps", -1)), duration_s=float(d.get("duration_s", 0.0)),
                   time=float(d.get("time", 0.0)))

    def metric(self, key: str) -> float:
        return float(self.metrics.get(key, float("nan")))


BASELINE = "random"
"""variant label of the random-policy reference rows (uniform motion, perfect stopping), as the paper's 'Random'."""
BASELINE_VERSION = -1
"""policy_version of baseline rows: they belong to no trained version."""

BASE_COLUMNS = ("time", "run_id", "variant", "policy_version", "steps", "split", "env", "episodes", "duration_s")


def csv_columns(rows: list[ResultRow]) -> list[str]:
    metric_cols: list[str] = []
    for src in METRIC_KEYS.values():
        metric_cols += [src, src + "_se"]
    extra = sorted({k for r in rows for k in r.metrics} - set(metric_cols))
    return [*BASE_COLUMNS, *metric_cols, *extra]


def csv_lines(rows: list[ResultRow], columns: list[str], header: bool = True) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header:
        w.writerow(columns)
    metric_cols = columns[len(BASE_COLUMNS):]
    for r in rows:
        base = [f"{r.time:.3f}", r.run_id, r.variant, r.policy_version, r.steps, r.split, r.env, r.episodes,
                f"{r.duration_s:.3f}"]
        vals = [r.metrics.get(k) for k in metric_cols]
        w.writerow(base + ["" if v is None or not math.isfinite(v) else f"{v:.6g}" for v in vals])
    return buf.getvalue()


def _append(path: Path, text: str) -> None:
    with open(path, "a") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


class ResultsStore:
    """All rows of a run directory's evaluator, in arrival order."""

    def __init__(self, eval_dir: str | Path) -> None:
        self.dir = Path(eval_dir)
        self.jsonl = self.dir / "results.jsonl"
        self.csv = self.dir / "results.csv"
        self.rows: list[ResultRow] = self._load()
        self._csv_cols = self._csv_header()

    def _csv_header(self) -> list[str] | None:
        try:
            with open(self.csv, newline="") as fh:
                return next(csv.reader(fh), None)
        except OSError:
            return None

    def _load(self) -> list[ResultRow]:
        if not self.jsonl.is_file():
            return []
        rows = []
        for n, line in enumerate(self.jsonl.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(ResultRow.from_json(json.loads(line)))
            except (ValueError, KeyError, TypeError) as exc:  # a hand-edited file: keep the rest
                log.warning("%s:%d: skipping unreadable row (%s)", self.jsonl, n, exc)
        if rows:
            log.info("loaded %d earlier evaluation rows from %s", len(rows), self.jsonl)
        return rows

    def add(self, rows: list[ResultRow]) -> None:
        """Append the rows to both files (a week-long run must not rewrite megabytes per result); the CSV is
        rewritten only when a row brings a metric column it does not have yet."""
        self.rows.extend(rows)
        self.dir.mkdir(parents=True, exist_ok=True)
        _append(self.jsonl, "".join(json.dumps(r.to_json(), allow_nan=False) + "\n" for r in rows))
        cols = csv_columns(self.rows)
        if cols != self._csv_cols or not self.csv.is_file():
            atomic_write_text(self.csv, csv_lines(self.rows, cols))
            self._csv_cols = cols
        else:
            _append(self.csv, csv_lines(rows, cols, header=False))

    def flush(self) -> None:
        """Rewrite both files from the rows in memory (e.g. after a hand-edited file was loaded)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.jsonl, "".join(json.dumps(r.to_json(), allow_nan=False) + "\n" for r in self.rows))
        self._csv_cols = csv_columns(self.rows)
        atomic_write_text(self.csv, csv_lines(self.rows, self._csv_cols))

    def evaluated(self, split: str) -> set[int]:
        return {r.policy_version for r in self.rows if r.split == split and r.variant != BASELINE}

    def has_baseline(self, split: str, env: str) -> bool:
        return any(r.variant == BASELINE and r.split == split and r.env == env for r in self.rows)
