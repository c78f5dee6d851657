"""The paper's Table 2 layout from result rows: rows = policy (variant @ version), columns = evaluation
environments, cells ``SPL / R_mean`` with their standard errors."""

from __future__ import annotations

import math
from collections import OrderedDict

from saavn_common.evaluation.envs import DEFAULT_ENVS, column_label
from saavn_common.evaluation.results import BASELINE, ResultRow


def _num(mean: float, se: float, digits: int) -> str:
    if not math.isfinite(mean):
        return "–"
    if not math.isfinite(se):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f}±{se:.{digits}f}"


def cell(row: ResultRow) -> str:
    return (f"{_num(row.metric('spl'), row.metric('spl_se'), 3)} / "
            f"{_num(row.metric('r_mean'), row.metric('r_mean_se'), 1)}")


def env_order(rows: list[ResultRow]) -> list[str]:
    seen = list(OrderedDict.fromkeys(r.env for r in rows))
    known = [e for e in DEFAULT_ENVS if e in seen]
    return known + [e for e in seen if e not in known]


def render_table(rows: list[ResultRow], split: str, max_rows: int = 20, labels: dict[str, str] | None = None) -> str:
    """Markdown table of one split's rows; the newest ``max_rows`` policy versions (older ones are elided)."""
    rows = [r for r in rows if r.split == split]
    if not rows:
        return f"(no evaluation results on {split} yet)"
    envs = env_order(rows)
    latest: dict[tuple[str, int], dict[str, ResultRow]] = OrderedDict()
    for r in sorted(rows, key=lambda r: (r.policy_version, r.time)):
        latest.setdefault((r.variant, r.policy_version), {})[r.env] = r  # a re-evaluation replaces the older cell
    base = [k for k in latest if k[0] == BASELINE]  # the reference row always stays, on top
    keys = [k for k in latest if k[0] != BASELINE]
    dropped = max(0, len(keys) - max_rows)
    keys = base + keys[dropped:]
    labels = labels or {}
    episodes = sorted({r.episodes for r in rows})
    head = [f"**{split}** — cells: SPL / R_mean (± standard error over episodes), "
            f"{'/'.join(map(str, episodes))} episodes per cell", ""]
    cols = ["policy", "steps", *(labels.get(e, e) for e in envs)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for variant, version in keys:
        cells = latest[(variant, version)]
        steps = max((c.steps for c in cells.values()), default=-1)
        name = "random (baseline)" if variant == BASELINE else f"{variant or '?'} @ v{version}"
        lines.append("| " + " | ".join([name, str(steps) if steps >= 0 else "–",
                                        *(cell(cells[e]) if e in cells else "–" for e in envs)]) + " |")
    if dropped:
        lines.append(f"\n({dropped} older version{'s' if dropped > 1 else ''} in results.csv)")
    if any(v == BASELINE for v, _ in keys):
        lines.append("\nrandom (baseline): uniform motion with perfect stopping (STOP on the goal), as the paper's "
                     "'Random' row")
    return "\n".join(head + lines)


def render_report(rows: list[ResultRow], max_rows: int = 20, variant=None) -> str:
    """All splits, the main (most evaluated) one first, as the content of ``eval/table.md``."""
    splits = sorted({r.split for r in rows}, key=lambda s: -sum(r.split == s for r in rows))
    envs = {r.env for r in rows}
    labels = {e: column_label(e, variant) for e in envs}
    parts = ["# Evaluation", ""]
    for s in splits:
        parts += [render_table(rows, s, max_rows, labels), ""]
    return "\n".join(parts).rstrip() + "\n"
