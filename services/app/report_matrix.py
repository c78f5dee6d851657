"""The paper-style matrix of ``saavn report``: rows = trained runs (variant + seed) and the Random row, then the
mean ± s.e. over the seeds of each variant; columns = evaluation environments, grouped (Table 2 attackers, the
attack-strength sweep, each robustness suite); cells ``SPL / R_mean`` (:func:`.eval_table.cell`), the best of each
column in bold."""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from saavn_common.evaluation.envs import LEARNED, PROTOCOL_ENVS
from saavn_common.evaluation.results import ResultRow
from saavn_common.evaluation.table import cell, env_order
from services.app.report_sources import RunResults

MAIN = "attackers (Table 2)"
SWEEP = "attack-strength sweep (V fixed)"
LOCAL_ENVS = ("attacked_random", "attacked_own")
"""the local trainer's final evaluation names (its run's attacker settings, not the protocol's)."""
RANDOM_LABEL = "Random"
LEARNED_HEADER = "learned (each run's own)"


def env_group(name: str) -> str:
    """Which table an env column belongs to: Table 2's names, the V sweep (``X[V=..]`` only), or a robustness
    suite named by its settings (``[motion=sliding]`` → 'motion', an unknown base name such as a depth-noise env →
    that name), so env names added later land in a table of their own without code here."""
    base, _, spec = name.partition("[")
    if not spec:
        return MAIN if name in PROTOCOL_ENVS or name in (LEARNED, *LOCAL_ENVS) else f"robustness: {base}"
    keys = sorted({i.partition("=")[0].strip().lower() for i in spec.rstrip("]").split(",") if i.strip()})
    if keys == ["v"]:
        return SWEEP
    return "robustness: " + ", ".join(keys)


def grouped_envs(runs: list[RunResults]) -> "OrderedDict[str, list[str]]":
    rows = [r for run in runs for r in (*run.cells.values(), *run.random.values())]
    groups: OrderedDict[str, list[str]] = OrderedDict([(MAIN, []), (SWEEP, [])])
    for env in env_order(rows):
        groups.setdefault(env_group(env), []).append(env)
    known = list(PROTOCOL_ENVS) + [LEARNED, *LOCAL_ENVS]  # clean, then Table 2's P, V, C, PVC blocks
    groups[MAIN].sort(key=lambda e: known.index(e))
    return OrderedDict((g, envs) for g, envs in groups.items() if envs)


def random_row(runs: list[RunResults]) -> dict[str, ResultRow]:
    """The random baseline per env, from the first run that has it (the protocol envs are run-independent)."""
    out: dict[str, ResultRow] = {}
    for run in runs:
        for env, row in run.random.items():
            out.setdefault(env, row)
    return out


def _mean_se(vals: list[float]) -> tuple[float, float]:
    v = [x for x in vals if math.isfinite(x)]
    if not v:
        return math.nan, math.nan
    se = float(np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
    return float(np.mean(v)), se


def seed_aggregates(runs: list[RunResults]) -> "OrderedDict[str, dict[str, ResultRow]]":
    """Per variant with two or more seeds: per env the mean of the runs' means and its s.e. over seeds."""
    by: OrderedDict[str, list[RunResults]] = OrderedDict()
    for run in runs:
        by.setdefault(run.variant, []).append(run)
    out: OrderedDict[str, dict[str, ResultRow]] = OrderedDict()
    for variant, group in by.items():
        if len(group) < 2:
            continue
        cells: dict[str, ResultRow] = {}
        for env in {e for r in group for e in r.cells}:
            have = [r.cells[env] for r in group if env in r.cells]
            metrics: dict[str, float] = {}
            for key in ("spl", "r_mean", "success", "sspl"):
                metrics[key], metrics[key + "_se"] = _mean_se([c.metric(key) for c in have])
            cells[env] = ResultRow("report", 0, have[0].split, env, sum(c.episodes for c in have), metrics,
                                   variant=variant, steps=max(c.steps for c in have))
        out[f"{variant} (mean of {len(group)} seeds: {', '.join(str(r.seed) for r in group)})"] = cells
    return out


def _best(rows: list[dict[str, ResultRow]], env: str, key: str) -> float | None:
    """The column's best mean, or None when fewer than two rows differ (nothing to single out)."""
    vals = [r[env].metric(key) for r in rows if env in r and math.isfinite(r[env].metric(key))]
    if len(set(vals)) < 2:
        return None
    return max(vals)


def _cell(row: ResultRow | None, best_spl: float | None, best_r: float | None) -> str:
    if row is None:
        return "–"
    spl, r = cell(row).split(" / ")
    if best_spl is not None and row.metric("spl") == best_spl:
        spl = f"**{spl}**"
    if best_r is not None and row.metric("r_mean") == best_r:
        r = f"**{r}**"
    return f"{spl} / {r}"


def render_matrix(rows: "OrderedDict[str, dict[str, ResultRow]]", envs: list[str], first: str = "policy") -> str:
    """A Markdown table: a row per label, a column per env, best SPL and best R_mean of each column in bold."""
    order = list(rows.values())
    best = {e: (_best(order, e, "spl"), _best(order, e, "r_mean")) for e in envs}
    heads = [LEARNED_HEADER if e == LEARNED else e for e in envs]
    lines = ["| " + " | ".join([first, "steps", *heads]) + " |", "|" + "---|" * (len(envs) + 2)]
    for label, cells in rows.items():
        steps = max((c.steps for c in cells.values()), default=-1)
        lines.append("| " + " | ".join([label, str(steps) if steps >= 0 else "–",
                                        *(_cell(cells.get(e), *best[e]) for e in envs)]) + " |")
    return "\n".join(lines)


def run_rows(runs: list[RunResults]) -> "OrderedDict[str, dict[str, ResultRow]]":
    """One row per run (variant + seed; a repeated label gets its directory name) and the Random row."""
    rows: OrderedDict[str, dict[str, ResultRow]] = OrderedDict()
    for run in sorted(runs, key=lambda r: (r.variant, r.seed)):
        label = run.label if run.label not in rows else f"{run.label} ({run.run_dir.name})"
        rows[label] = run.cells
    rnd = random_row(runs)
    if rnd:
        rows[RANDOM_LABEL] = rnd
    return rows


def matrix_section(runs: list[RunResults], envs: list[str]) -> list[str]:
    """The per-run table and, where a variant has several seeds, the mean ± s.e. table (with Random again)."""
    out = [render_matrix(run_rows(runs), envs)]
    agg = seed_aggregates(runs)
    if agg:
        rnd = random_row(runs)
        if rnd:
            agg[RANDOM_LABEL] = rnd
        out += ["", "Mean ± s.e. over seeds (of the per-run means):", "", render_matrix(agg, envs, "variant")]
    return out

