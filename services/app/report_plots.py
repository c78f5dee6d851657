"""The figures of ``saavn report`` (Agg backend, PNG at 200 dpi + PDF, written atomically next to report.md): the
learning curves of every variant (mean over seeds, 95 % bootstrap band) on one figure, the attack-strength sweep,
and clean-vs-attacked trajectory maps."""

from __future__ import annotations

import math
import re
from pathlib import Path

from saavn_common.plots import agg_pyplot, save_figure, steps_axis
from services.app.report_matrix import SWEEP, env_group, random_row
from services.app.report_sources import RunResults

_V = re.compile(r"(?:^|[\[,])\s*[vV]\s*=\s*([0-9.]+)")
def plot_learning_curves(runs: list[RunResults], path: Path) -> Path | None:
    """SR and SPL against environment steps: per variant the mean over its seeds with a 95 % bootstrap band
    (:mod:`.curve_stats`), the same quantity on every line (validation on held-out episodes when every run has it,
    else training episodes), legend outside the data; PNG (200 dpi) and PDF. None when no run has a curve."""
    from services.app.curve_stats import curve_quantity, variant_bands

    runs = [r for r in runs if r.curve or (r.run_dir / "eval" / "results.jsonl").is_file()]
    quantity = curve_quantity(runs)
    bands = {m: variant_bands(runs, quantity, m) for m in ("success", "spl")}
    if not any(bands.values()):
        return None
    plt = agg_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(r.variant for r in runs))
    for ax, metric in zip(axes, ("success", "spl")):
        for b in bands[metric]:
            c = colors[variants.index(b.label) % len(colors)]
            few = len(b.steps) < 30  # a short run: its few points stay visible
            ax.plot(b.steps, b.mean, color=c, lw=1.8, marker="o" if few else None, ms=3,
                    label=f"{b.label} (n={b.seeds})")
            if b.seeds > 1:
                ax.fill_between(b.steps, b.lo, b.hi, color=c, alpha=0.2, lw=0)
        steps_axis(ax)
        name = "SR" if metric == "success" else "SPL"
        ax.set_ylabel(f"{'validation' if quantity == 'validation' else 'training'} {name} (0–1)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
                   title="variant (seeds)", title_fontsize=8)
    what = ("clean env, evaluator's held-out episodes" if quantity == "validation"
            else "training episodes, running mean")
    fig.suptitle(f"learning curves: mean over seeds, 95 % bootstrap CI ({what})", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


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
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    ax.set_title(f"attack-strength sweep ({', '.join(bases)}[V=…])")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectory_pair(clean, attacked, path: Path, title: str) -> Path:
    """Two top-down maps of the same episode (same start and goal): clean | attacked. ``clean`` / ``attacked``:
    (EpisodeRecord, scene record dict)."""
    from services.app.episode_map import draw_map

    plt = agg_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.4))
    for ax, (ep, scene) in zip(axes, (clean, attacked)):
        draw_map(ax, ep, scene)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def final_score_envs(runs: list[RunResults]) -> list[str]:
    """The Table 2 columns (clean, the attackers) that at least one run has a cell for, in the matrix's order."""
    from services.app.report_matrix import MAIN, grouped_envs

    return [e for e in grouped_envs(runs).get(MAIN, []) if any(e in r.cells for r in runs)]


def final_scores_title(runs: list[RunResults], commit: str | None = None) -> str:
    """Names the split and episodes behind the points (and the commit, for a bench's figure): every point of the
    figure is the same quantity."""
    rows = [row for r in runs for row in r.cells.values()]
    splits = sorted({row.split for row in rows if row.split})
    eps = sorted({int(row.episodes) for row in rows if row.episodes})
    what = f"split {', '.join(splits) or '?'}, {'/'.join(map(str, eps)) or '?'} episodes per cell"
    return ("final scores: mean over seeds with a 95 % bootstrap CI (dots: seeds)\n"
            + (f"commit {commit}, " if commit else "") + what)


def plot_final_scores(runs: list[RunResults], path: Path, title: str = "") -> Path | None:
    """SR and SPL of every variant in every Table 2 env: each seed a dot, the mean over seeds with a 95 % bootstrap
    CI (:func:`.curve_stats.bootstrap_band`, resampling seeds), the random baseline a dashed bar per env; the same
    quantity at every point (one split, one protocol). None when no run has such a cell."""
    import numpy as np

    from services.app.curve_stats import bootstrap_band

    envs = final_score_envs(runs)
    if not envs:
        return None
    variants = list(dict.fromkeys(r.variant for r in runs))
    base = random_row(runs)
    plt = agg_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 2.2 * len(envs) + 3.5), 3.8), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    width = 0.8 / len(variants)
    for ax, metric in zip(axes, ("success", "spl")):
        for vi, variant in enumerate(variants):
            c = colors[vi % len(colors)]
            for ei, env in enumerate(envs):
                vals = np.array([r.cells[env].metric(metric) for r in runs if r.variant == variant and env in r.cells])
                vals = vals[np.isfinite(vals)]
                if not len(vals):
                    continue
                x = ei + (vi - (len(variants) - 1) / 2) * width
                mean, lo, hi = (float(a[0]) for a in bootstrap_band(vals[:, None]))
                ax.scatter(np.full(len(vals), x), vals, s=12, facecolors="none", edgecolors=c, lw=0.8, zorder=2)
                ax.errorbar([x], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", ms=5, color=c, capsize=3,
                            zorder=3, label=f"{variant} (n={len(vals)})" if ei == 0 else None)
        for ei, env in enumerate(envs):
            if env in base and np.isfinite(base[env].metric(metric)):
                ax.hlines(base[env].metric(metric), ei - 0.45, ei + 0.45, colors="0.4", linestyles="--", lw=1,
                          label="Random (perfect stopping)" if ei == 0 else None, zorder=1)
        # names like PVC_random run into each other once the legend squeezes the axes: slant them past two envs
        slant = len(envs) > 2
        ax.set_xticks(range(len(envs)), envs, rotation=20 if slant else 0, ha="right" if slant else "center")
        ax.set_xlim(-0.6, len(envs) - 0.4)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel(f"test {'SR' if metric == 'success' else 'SPL'} (0–1)")
        ax.grid(alpha=0.3, axis="y")
    handles, labels = axes[1].get_legend_handles_labels()
    axes[1].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
                   title="trained (seeds)", title_fontsize=8)
    fig.suptitle(title or final_scores_title(runs), fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
