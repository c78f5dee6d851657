"""Top-down trajectory maps drawn from a run's MCAP recordings (``saavn episodes render RUN_DIR``; ``saavn report``
puts clean and attacked episodes side by side). The recordings themselves are ``saavn_common.bus.recording``'s:
this module only draws, so the library carries no plotting."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, Mapping

from saavn_common.atomic import atomic_write_bytes
from saavn_common.bus.recording import EpisodeRecord, find_recordings, read_episodes
from saavn_common.errors import UserError

def draw_episode(ax: Any, ep: EpisodeRecord, scene: Mapping[str, Any]) -> None:
    """Top-down map on ``ax`` (x right, z down as in SoundSpaces maps): occupancy and walls from the scene graph,
    the agent's path coloured by time, attacker positions sized by volume, goal (``episode_map.draw_map``; also
    used by ``saavn report`` for clean vs attacked side by side)."""
    from services.app.episode_map import draw_map

    draw_map(ax, ep, scene)
    ax.set_title(f"{ep.scene} ep {ep.episode_id} [{ax.get_title()}] v{ep.policy_version}", fontsize=9)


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
