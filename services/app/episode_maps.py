"""Top-down trajectory maps drawn from a run's MCAP recordings (``saavn episodes render RUN_DIR``; ``saavn report``
puts clean and attacked episodes side by side). The recordings themselves are ``saavn_common.bus.recording``'s:
this module only draws, so the library carries no plotting."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from saavn_common.atomic import atomic_write_bytes
from saavn_common.bus.recording import EpisodeRecord, find_recordings, read_episodes
from saavn_common.errors import UserError

AGENT_COLOR = "#1f77b4"
ATTACKER_COLORS = ("#d62728", "#ff7f0e", "#9467bd", "#8c564b")


def draw_episode(ax: Any, ep: EpisodeRecord, scene: Mapping[str, Any]) -> None:
    """Top-down map on ``ax`` (x right, z down as in SoundSpaces maps): scene graph, agent path, attacker paths,
    goal (also used by ``saavn report`` for clean vs attacked side by side)."""
    pos = np.asarray(scene["positions"], dtype=float).reshape(-1, 3)
    index = {int(n): i for i, n in enumerate(scene["nodes"])}
    if scene.get("edges"):
        segs = [(pos[index[a]][[0, 2]], pos[index[b]][[0, 2]]) for a, b in scene["edges"]
                if a in index and b in index]
        from matplotlib.collections import LineCollection
        ax.add_collection(LineCollection(segs, colors="#dddddd", linewidths=0.8, zorder=1))
    ax.scatter(pos[:, 0], pos[:, 2], s=6, c="#bbbbbb", zorder=2, label="navigable points")
    agent = np.asarray(ep.agent["positions"], dtype=float).reshape(-1, 3)
    if len(agent):
        ax.plot(agent[:, 0], agent[:, 2], "-o", color=AGENT_COLOR, ms=3, lw=2, zorder=4, label="agent")
        ax.scatter(agent[0, 0], agent[0, 2], s=80, marker="s", c=AGENT_COLOR, edgecolors="k", zorder=5,
                   label="agent start")
        ax.scatter(agent[-1, 0], agent[-1, 2], s=80, marker="X", c=AGENT_COLOR, edgecolors="k", zorder=5,
                   label="agent end")
    for i, track in enumerate(ep.attackers):
        p = np.asarray(track.get("positions", []), dtype=float).reshape(-1, 3)
        if not len(p):
            continue
        color = ATTACKER_COLORS[i % len(ATTACKER_COLORS)]
        # marker size grows with the attacker's volume index, so loud stretches stand out
        vol = np.asarray(track.get("volumes", [0] * len(p)), dtype=float)[: len(p)]
        ax.plot(p[:, 0], p[:, 2], "--", color=color, lw=1.5, zorder=3, label=f"attacker {i}")
        ax.scatter(p[:, 0], p[:, 2], s=8 + 6 * vol, c=color, alpha=0.6, zorder=3)
    g = np.asarray(ep.goal_position, dtype=float)
    ax.scatter(g[0], g[2], s=260, marker="*", c="gold", edgecolors="k", zorder=6, label="goal (sound source)")
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    m = ep.metrics
    score = " ".join(f"{k}={float(m[k]):.2f}" for k in ("success", "spl", "reward") if m.get(k) is not None)
    ax.set_title(f"{ep.scene} ep {ep.episode_id} [{ep.env}] v{ep.policy_version}\n{score}", fontsize=9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7, frameon=False)


def render_episode(ep: EpisodeRecord, scene: Mapping[str, Any], path: str | os.PathLike, dpi: int = 120) -> Path:
    """One episode's top-down map (:func:`draw_episode`) as a PNG, written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    try:
        draw_episode(ax, ep, scene)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    out = Path(path)
    atomic_write_bytes(out, buf.getvalue())
    return out


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:80]


def render_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, *, limit: int | None = None,
               env: str | None = None, episode_id: str | None = None) -> list[Path]:
    """Render recorded episodes of a run to ``out_dir`` (default ``RUN_DIR/renders``); returns the PNG paths."""
    run_dir = Path(run_dir)
    if not find_recordings(run_dir):
        raise UserError(f"no .mcap recordings under {run_dir}")
    out = Path(out_dir) if out_dir is not None else (run_dir if run_dir.is_dir() else run_dir.parent) / "renders"
    written: list[Path] = []
    for n, (ep, scene) in enumerate(read_episodes(run_dir)):
        if env is not None and ep.env != env or episode_id is not None and ep.episode_id != episode_id:
            continue
        name = f"{len(written):04d}_{_safe(ep.env)}_v{ep.policy_version}_{_safe(ep.scene)}_{_safe(ep.episode_id)}.png"
        written.append(render_episode(ep, scene, out / name))
        if limit is not None and len(written) >= limit:
            break
    if not written:
        raise UserError(f"no recorded episodes under {run_dir} match the selection")
    return written
