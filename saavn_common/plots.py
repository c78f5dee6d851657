"""Learning-curve figure shared by the local trainer and the learner service (written atomically)."""

from __future__ import annotations

from pathlib import Path

from .atomic import atomic_open


def plot_curve(curve: list[dict], path: Path, title: str) -> None:
    """Return, SR and SPL (running means over the last episodes) against steps; written atomically."""
    if not curve:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.ticker import EngFormatter

    steps = [r["step"] for r in curve]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.plot(steps, [r["r_mean"] for r in curve])
    a1.set_xlabel("steps")
    a1.set_ylabel("episode return (running mean)")
    a2.plot(steps, [r["success"] for r in curve], label="SR")
    a2.plot(steps, [r["spl"] for r in curve], label="SPL")
    a2.set_xlabel("steps")
    a2.set_ylim(0, 1)
    for ax in (a1, a2):
        ax.xaxis.set_major_formatter(EngFormatter())  # 100k, 200k: plain integers ran into each other
    a2.legend()
    fig.suptitle(f"saavn train --local: {title}")
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    plt.close(fig)


def agg_pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (reports run headless, in tests and on servers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def steps_axis(ax, label: str = "environment steps", nbins: int = 6) -> None:
    """An x axis of step counts that stays readable: engineering ticks (100k, 1.5M) and at most ``nbins`` of them,
    so long runs never print digits running into each other."""
    from matplotlib.ticker import EngFormatter, MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=nbins, integer=True))
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_xlabel(label)


def save_figure(fig, path: Path, dpi: int = 200) -> Path:
    """``path`` (a .png, ``dpi`` ≥ 150 for print) and the same figure as vector PDF beside it (``.pdf``), both
    atomically; closes the figure. Returns the PNG's path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        for p, fmt in ((path, "png"), (path.with_suffix(".pdf"), "pdf")):
            with atomic_open(p, "wb") as fh:
                fig.savefig(fh, format=fmt, dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def save_png(fig, path: Path, dpi: int = 100) -> Path:
    """Write ``fig`` as a PNG atomically (readers never see a half-written image) and close it."""
    import matplotlib.pyplot as plt

    try:
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)
