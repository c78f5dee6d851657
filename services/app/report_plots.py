"""The figures of ``saavn report`` (Agg backend, PNGs written atomically next to report.md): every run's learning
curve on one figure, the attack-strength sweep, and clean-vs-attacked trajectory maps."""

from __future__ import annotations

import math
import re
from pathlib import Path

from saavn_common.plots import agg_pyplot, save_png, steps_axis
from services.app.report_matrix import SWEEP, env_group, random_row
from services.app.report_sources import RunResults

_V = re.compile(r"(?:^|[\[,])\s*[vV]\s*=\s*([0-9.]+)")
MAX_POINTS = 2000


def _thin(rows: list[dict]) -> list[dict]:
    step = max(1, len(rows) // MAX_POINTS)
    return rows[::step] + ([rows[-1]] if rows and (len(rows) - 1) % step else [])


def plot_learning_curves(runs: list[RunResults], path: Path) -> Path | None:
    """Training SR and SPL (running means over the recent training episodes) against environment steps, a line per
    run; None when no run has a curve."""
    runs = [r for r in runs if r.curve]
    if not runs:
        return None
    plt = agg_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(r.variant for r in runs))
    styles = ("-", "--", ":", "-.")
    for i, run in enumerate(runs):
        rows = _thin(run.curve)
        x = [int(r.get("step", 0)) for r in rows]
        color = colors[variants.index(run.variant) % len(colors)]
        style = styles[sum(r.variant == run.variant for r in runs[:i]) % len(styles)]
        for ax, key in zip(axes, ("success", "spl")):
            ax.plot(x, [float(r.get(key, math.nan)) for r in rows], style, color=color, lw=1.4, label=run.label,
                    marker="o" if len(rows) < 30 else None, ms=3)  # a short run: its few points stay visible
    for ax, name in zip(axes, ("success rate (SR)", "SPL")):
        steps_axis(ax)
        ax.set_ylabel(f"training {name}, running mean (0–1)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8, loc="best")
    fig.suptitle("learning curves (training episodes)")
    fig.tight_layout()
    return save_png(fig, path)


def sweep_points(runs: list[RunResults]) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """{series label: {base env: [(V, SPL, s.e.)...]}} of the sweep columns (``X[V=..]``), Random included."""
    out: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    series = [(r.label, r.cells) for r in runs] + [("Random", random_row(runs))]
    for label, cells in series:
        for env, row in cells.items():
            m = _V.search(env)
            if env_group(env) != SWEEP or m is None:
                continue
            out.setdefault(label, {}).setdefault(env.partition("[")[0], []).append(
                (float(m.group(1)), row.metric("spl"), row.metric("spl_se")))
    for per in out.values():
        for pts in per.values():
            pts.sort()
    return out


def plot_sweep(runs: list[RunResults], path: Path) -> Path | None:
    """SPL against the fixed attacker volume V (the paper's Fig. 5), a line per run and base env, s.e. bars."""
    pts = sweep_points(runs)
    if not pts:
        return None
    plt = agg_pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    bases = sorted({b for per in pts.values() for b in per})
    n = sum(len(per) for per in pts.values())
    for i, (label, base, p) in enumerate((lb, b, p) for lb, per in pts.items() for b, p in per.items()):
        se = [s if math.isfinite(s) else 0.0 for _, _, s in p]
        name = label if len(bases) == 1 else f"{label}, {base}"
        dx = (i - (n - 1) / 2) * 0.008  # a small sideways offset: equal curves stay visible side by side
        ax.errorbar([v + dx for v, _, _ in p], [s for _, s, _ in p], yerr=se, marker="o", ms=4, capsize=3,
                    ls="--" if label == "Random" else "-", label=name)
    ax.set_xlabel("attacker volume V (fixed, fraction of full scale)")
    ax.set_ylabel("SPL (0–1)")
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"attack-strength sweep ({', '.join(bases)}[V=…])")
    fig.tight_layout()
    return save_png(fig, path)


def plot_trajectory_pair(clean, attacked, path: Path, title: str) -> Path:
    """Two top-down maps of the same episode (same start and goal): clean | attacked. ``clean`` / ``attacked``:
    (EpisodeRecord, scene record dict)."""
    from services.app.episode_maps import draw_episode

    plt = agg_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, (ep, scene) in zip(axes, (clean, attacked)):
        draw_episode(ax, ep, scene)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, dpi=90)
