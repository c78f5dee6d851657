"""Navigation metrics of paper appx. F, per episode (see ``NavSim.episode_metrics``) and aggregated.

SPL = S·l/max(p, l); SSPL = max(0, 1 − d_a/d)·l/max(p, l); SR = S; R_mean = episode reward; DTG = d_a;
NDTG = d_a/d — with l the shortest-path (geodesic) length from start to goal, p the executed path length,
d_a the geodesic distance to the goal at the end and d the one at the start.  Aggregates are mean ± standard error
(sample std / sqrt(n)) over episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

@dataclass(frozen=True)
class Metric:
    """One navigation metric: every place that shows, stores or exports it reads this entry (adding a metric is
    its entry here and its formula in :func:`episode_metrics`)."""

    name: str
    """key in the episode dicts and aggregates."""
    label: str
    """column header in tables (the paper's symbol)."""
    digits: int
    """decimals in tables."""
    table: bool = True
    """a column of the evaluation tables (saavn eval, saavn env rollout, the evaluator's table)."""
    stored: str = ""
    """key in EvalResult.metrics and RUN_DIR/eval/results.jsonl (default ``name``; mean return is stored as the
    paper's ``r_mean``, and existing result files keep that name)."""
    prometheus: str = ""
    """the evaluator's gauge (``saavn_eval_<this>``, labels env and split; empty: not exported)."""
    doc: str = ""
    """the gauge's help text."""
    panel: tuple[str, str] = ()
    """(title, Grafana unit) of its panel on the dashboard's Evaluation row (deploy/grafana/make_dashboard.py)."""

    @property
    def key(self) -> str:
        return self.stored or self.name


REGISTRY: tuple[Metric, ...] = (
    # SPL and SR are ratios in [0, 1] as the paper reports them, not percentages
    Metric("spl", "SPL", 3, prometheus="spl_ratio", doc="Mean SPL of the last evaluation",
           panel=("Eval SPL per environment (0-1)", "ratio")),
    Metric("sspl", "SSPL", 3),
    Metric("success", "SR", 3, prometheus="success_ratio", doc="Success rate of the last evaluation",
           panel=("Eval success rate per environment (0-1)", "ratio")),
    Metric("reward", "R_mean", 1, stored="r_mean", prometheus="reward_mean",
           doc="Mean episode return of the last evaluation", panel=("Eval R_mean per environment", "short")),
    Metric("dtg", "DTG", 2),
    Metric("ndtg", "NDTG", 3),
    Metric("length", "length", 1, table=False),
    Metric("path", "path (m)", 2, table=False, prometheus="path_length_meters",
           doc="Mean executed path length p of the last evaluation (m)",
           panel=("Eval path length per environment (m)", "lengthm")),
    Metric("collisions", "collisions", 1, table=False),
)
BY_NAME = {m.name: m for m in REGISTRY}
METRICS = tuple(m.name for m in REGISTRY if m.table)
"""the table columns, in order."""
LABELS = {m.name: m.label for m in REGISTRY}
AGGREGATED = tuple(m.name for m in REGISTRY)


def episode_metrics(success: bool, shortest: float, path: float, start_distance: float, final_distance: float,
                    reward: float, length: int = 0, collisions: int = 0) -> dict:
    """The per-episode metric dict from its raw quantities (same formulas as the simulator uses)."""
    ratio = shortest / max(path, shortest) if max(path, shortest) > 0 else 1.0
    d0, da = start_distance, final_distance
    return {
        "success": float(success), "spl": float(success) * ratio,
        "sspl": max(0.0, 1.0 - da / d0) * ratio if d0 > 0 else float(success),
        "reward": float(reward), "dtg": da, "ndtg": da / d0 if d0 > 0 else 0.0,
        "length": length, "collisions": collisions, "path": path,
    }


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    v = [float(x) for x in values]
    n = len(v)
    if n == 0:
        return math.nan, math.nan
    m = sum(v) / n
    if n == 1:
        return m, 0.0
    var = sum((x - m) ** 2 for x in v) / (n - 1)
    return m, math.sqrt(var / n)


def aggregate(episodes: list[dict]) -> dict[str, dict[str, float]]:
    """{metric: {"mean": m, "se": standard error}} over episodes, plus {"episodes": {"n": n}}. A metric some
    episode lacks (recorded before the metric existed) is NaN, never a mean over the episodes that have it."""
    def stat(k: str) -> dict[str, float]:
        vals = [e.get(k) for e in episodes]
        return dict(zip(("mean", "se"), (math.nan, math.nan) if None in vals else mean_se(vals)))

    out: dict[str, dict[str, float]] = {k: stat(k) for k in AGGREGATED}
    out["episodes"] = {"n": len(episodes)}
    return out


def format_table(agg: dict[str, dict[str, float]], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'metric':<11}{'mean':>10}{'± s.e.':>10}")
    for k in AGGREGATED:
        lines.append(f"{LABELS[k]:<11}{agg[k]['mean']:>10.3f}{agg[k]['se']:>10.3f}")
    lines.append(f"{'episodes':<11}{agg['episodes']['n']:>10d}")
    return "\n".join(lines)
