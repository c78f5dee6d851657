"""Learning curves aggregated over seeds, as RL papers report them: per variant, the mean over its seeds at each
environment step with a 95 % bootstrap confidence interval (``scipy.stats.bootstrap``, percentile method, resampling
seeds).

Why not ``rliable`` (the field's reference for IQM and stratified-bootstrap intervals): its latest release (1.2.0)
requires ``arch<8``, which fails to import under pandas 3, and it would pull arch, statsmodels, seaborn and pandas
into every image for one function; with one task per figure its stratified bootstrap *is* the plain bootstrap over
runs, and the IQM of 3 seeds is their mean (rliable trims ``int(0.25 n)`` = 0 of them). scipy is already a
dependency and gives the same interval.

Which quantity: ``curve_quantity`` picks one for the whole figure, so every line means the same thing — validation
SPL/SR of the clean env on held-out episodes (the evaluator's ``eval/results.jsonl``) when every run has it, else
the training-episode running means of ``curve.jsonl`` (then labelled so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from saavn_common.evaluation.results import BASELINE, ResultsStore
from services.app.report_sources import RunResults

GRID_POINTS = 100


@dataclass
class Band:
    label: str
    steps: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    seeds: int


def validation_points(run: RunResults, metric: str) -> list[tuple[int, float]]:
    """(env step, metric) of the clean env on the evaluator's split, one per evaluated version."""
    path = run.run_dir / "eval" / "results.jsonl"
    if not path.is_file():
        return []
    rows = [r for r in ResultsStore(run.run_dir / "eval").rows
            if r.variant != BASELINE and r.env == "clean" and r.steps >= 0]
    if not rows:
        return []
    # the evaluator's split (validation, held-out episodes): the one it scored most, a val_* split first
    splits = sorted({r.split for r in rows}, key=lambda s: (not s.startswith("val"), -sum(r.split == s for r in rows)))
    rows = [r for r in rows if r.split == splits[0]]
    by_step = {r.steps: r.metric(metric) for r in sorted(rows, key=lambda r: r.time)}  # a re-evaluation wins
    return sorted((s, v) for s, v in by_step.items() if math.isfinite(v))


def training_points(run: RunResults, key: str) -> list[tuple[int, float]]:
    pts = [(int(r.get("step", 0)), float(r.get(key, math.nan))) for r in run.curve]
    return [(s, v) for s, v in pts if math.isfinite(v)]


def curve_quantity(runs: list[RunResults]) -> str:
    """``validation`` when every run has at least two evaluated versions, else ``training``."""
    return "validation" if runs and all(len(validation_points(r, "spl")) >= 2 for r in runs) else "training"


def points(run: RunResults, quantity: str, metric: str) -> list[tuple[int, float]]:
    """``metric``: ``spl`` or ``success``."""
    return validation_points(run, metric) if quantity == "validation" else training_points(run, metric)


def bootstrap_band(curves: np.ndarray, confidence: float = 0.95, resamples: int = 2000,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lo, hi) over the rows (seeds) of ``curves`` (seeds × steps); with one seed the band is the line."""
    mean = curves.mean(axis=0)
    if curves.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    from scipy.stats import bootstrap

    res = bootstrap((curves,), np.mean, axis=0, vectorized=True, confidence_level=confidence,
                    n_resamples=resamples, method="percentile", rng=np.random.default_rng(seed))
    lo, hi = res.confidence_interval
    # all seeds equal at a step: the interval is degenerate (NaN from scipy), the band is the line
    return mean, np.where(np.isfinite(lo), lo, mean), np.where(np.isfinite(hi), hi, mean)


def variant_bands(runs: list[RunResults], quantity: str, metric: str) -> list[Band]:
    """One band per variant (in first-seen order): each seed's curve interpolated onto a common step grid (the
    seeds' steps) up to the shortest seed's last step (no extrapolation past a seed's data)."""
    out = []
    for variant in dict.fromkeys(r.variant for r in runs):
        series = [p for r in runs if r.variant == variant and len(p := points(r, quantity, metric)) >= 1]
        if not series:
            continue
        start = max(p[0][0] for p in series)
        end = min(p[-1][0] for p in series)
        # the seeds' own steps in the common range (synchronous runs share them: no interpolated points), thinned
        grid = np.unique([st for p in series for st, _ in p if start <= st <= end]).astype(float)
        if not len(grid):  # seeds with disjoint step ranges: one point, at the shortest seed's end
            grid = np.array([float(end)])
        grid = grid[np.linspace(0, len(grid) - 1, min(GRID_POINTS, len(grid))).round().astype(int)]
        curves = np.stack([np.interp(grid, [s for s, _ in p], [v for _, v in p]) for p in series])
        mean, lo, hi = bootstrap_band(curves)
        out.append(Band(variant, grid, mean, lo, hi, len(series)))
    return out
