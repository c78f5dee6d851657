"""Navigation metrics of paper appx. F, per episode (see ``NavSim.episode_metrics``) and aggregated.

SPL = S·l/max(p, l); SSPL = max(0, 1 − d_a/d)·l/max(p, l); SR = S; R_mean = episode reward; DTG = d_a;
NDTG = d_a/d — with l the shortest-path (geodesic) length from start to goal, p the executed path length,
d_a the geodesic distance to the goal at the end and d the one at the start.  Aggregates are mean ± standard error
(sample std / sqrt(n)) over episodes.
"""

from __future__ import annotations

import math
from typing import Iterable

METRICS = ("spl", "sspl", "success", "reward", "dtg", "ndtg")
LABELS = {"spl": "SPL", "sspl": "SSPL", "success": "SR", "reward": "R_mean", "dtg": "DTG", "ndtg": "NDTG",
          "length": "length", "collisions": "collisions"}
AGGREGATED = METRICS + ("length", "collisions")


def episode_metrics(success: bool, shortest: float, path: float, start_distance: float, final_distance: float,
                    reward: float, length: int = 0, collisions: int = 0) -> dict:
    """The per-episode metric dict from its raw quantities (same formulas as the simulator uses)."""
    ratio = shortest / max(path, shortest) if max(path, shortest) > 0 else 1.0
    d0, da = start_distance, final_distance
    return {
        "success": float(success), "spl": float(success) * ratio,
        "sspl": max(0.0, 1.0 - da / d0) * ratio if d0 > 0 else float(success),
        "reward": float(reward), "dtg": da, "ndtg": da / d0 if d0 > 0 else 0.0,
        "length": length, "collisions": collisions,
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
    """{metric: {"mean": m, "se": standard error}} over episodes, plus {"episodes": {"n": n}}."""
    out: dict[str, dict[str, float]] = {k: dict(zip(("mean", "se"), mean_se(e[k] for e in episodes)))
                                        for k in AGGREGATED}
    out["episodes"] = {"n": len(episodes)}
    return out


def format_table(agg: dict[str, dict[str, float]], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'metric':<11}{'mean':>10}{'± s.e.':>10}")
    for k in AGGREGATED:
        lines.append(f"{LABELS[k]:<11}{agg[k]['mean']:>10.3f}{agg[k]['se']:>10.3f}")
    lines.append(f"{'episodes':<11}{agg['episodes']['n']:>10d}")
    return "\n".join(lines)
