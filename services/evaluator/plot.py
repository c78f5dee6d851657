"""Learning curves of the evaluation: SPL and SR against trained steps (or version) per environment, PNG."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from saavn_common.atomic import atomic_write_bytes

from saavn_common.evaluation.results import BASELINE, ResultRow
from saavn_common.evaluation.table import env_order


def plot_learning_curve(rows: list[ResultRow], path: str | Path, split: str, title: str = "") -> Path | None:
    """One line per env with a ±1 s.e. band; x = learner steps when every row knows them, else the version.
    Written atomically; returns None when ``split`` has no rows."""
    baselines = {r.env: r for r in rows if r.split == split and r.variant == BASELINE}
    rows = [r for r in rows if r.split == split and r.variant != BASELINE]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_steps = all(r.steps >= 0 for r in rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    try:
        for env in env_order(rows):
            pts: dict[int, ResultRow] = {}
            for r in sorted((r for r in rows if r.env == env), key=lambda r: r.time):
                pts[r.policy_version] = r  # the newest evaluation of a version wins
            ordered = sorted(pts.values(), key=lambda r: r.policy_version)
            x = np.array([r.steps if by_steps else r.policy_version for r in ordered], dtype=float)
            for ax, key in zip(axes, ("spl", "success")):
                y = np.array([r.metric(key) for r in ordered])
                se = np.nan_to_num(np.array([r.metric(key + "_se") for r in ordered]))
                (line,) = ax.plot(x, y, "-o", ms=3, label=env)
                ax.fill_between(x, y - se, y + se, color=line.get_color(), alpha=0.15, lw=0)
                if env in baselines:  # the random policy in the same env, as a dashed reference
                    ax.axhline(baselines[env].metric(key), color=line.get_color(), ls="--", lw=0.8, alpha=0.7)
        for ax, name in zip(axes, ("SPL", "SR (success rate)")):
            ax.set_xlabel("learner steps" if by_steps else "policy version")
            ax.set_ylabel(name)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[1].legend(fontsize=8, loc="best")
        suffix = " (dashed: random baseline)" if baselines else ""
        fig.suptitle((title or f"evaluation on {split}") + suffix)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
    finally:
        plt.close(fig)
    out = Path(path)
    atomic_write_bytes(out, buf.getvalue())
    return out
