"""Top-down map of one recorded episode, fit for a paper figure: the scene's occupancy and walls drawn from the
navigation graph, the agent's path coloured by time, the attacker's positions sized by its volume (with a size
legend), start / end / goal marked, the legend outside the map.

Only the graph is used (a real SoundSpaces tree has no floor plan, only ``graph.pkl`` and ``points.txt``): every
navigable point is a free grid cell; two grid neighbours the graph does not connect have a wall between them, and a
free cell's side with no neighbour at all is an outer wall.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

AGENT_CMAP = "viridis"
ATTACKER_COLORS = ("#d62728", "#ff7f0e", "#9467bd", "#8c564b")
FREE, WALL, OUTSIDE = "#f4f1ea", "#2b2b2b", "#bdbdbd"
VOLUME_LEVELS = 10  # the attacker's volume head: index 0..10 = V 0.0..1.0 (env/attacker.py)


def grid_size_of(scene: Mapping[str, Any], xz: np.ndarray) -> float:
    """The scene's grid step: the record's ``grid_size``, else the shortest distance between two points."""
    g = scene.get("grid_size")
    if g:
        return float(g)
    if len(xz) < 2:
        return 1.0
    d = np.sqrt(((xz[:, None, :] - xz[None, :, :]) ** 2).sum(-1))
    d[d < 1e-6] = np.inf
    return float(np.min(d))


def wall_segments(xz: np.ndarray, nodes: list[int], edges: list, grid: float) -> list[tuple]:
    """Segments between grid-neighbour cells the graph does not connect, and on free cells' outer sides."""
    # integer cell coordinates relative to the corner (np.round of x.5 / grid rounds half to even: 1.5 and 2.5
    # would share a cell)
    cell = {tuple(np.rint((p - xz.min(0)) / grid).astype(int)): i for i, p in enumerate(xz)}
    index = {int(n): i for i, n in enumerate(nodes)}
    linked = {frozenset((index[int(a)], index[int(b)])) for a, b in edges if int(a) in index and int(b) in index}
    h = grid / 2
    segs = []
    for (cx, cz), i in cell.items():
        x, z = xz[i]
        for dx, dz in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            j = cell.get((cx + dx, cz + dz))
            if j is not None and (j < i or frozenset((i, j)) in linked):
                continue  # drawn from the other side, or an open passage
            mx, mz = x + dx * h, z + dz * h
            segs.append(((mx - dz * h, mz - dx * h), (mx + dz * h, mz + dx * h)))
    return segs


def draw_map(ax: Any, ep: Any, scene: Mapping[str, Any], colorbar: bool = True) -> None:
    """``ep``: an EpisodeRecord (``agent`` / ``attackers`` tracks with positions, ``goal_position``, ``metrics``);
    ``scene``: its ``/scene`` record (``nodes``, ``positions``, ``edges``, ``grid_size``)."""
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    pos = np.asarray(scene["positions"], dtype=float).reshape(-1, 3)
    xz = pos[:, [0, 2]]
    grid = grid_size_of(scene, xz)
    ax.set_facecolor(OUTSIDE)
    ax.add_collection(PatchCollection([Rectangle((x - grid / 2, z - grid / 2), grid, grid) for x, z in xz],
                                      facecolor=FREE, edgecolor="none", zorder=0))
    ax.add_collection(LineCollection(wall_segments(xz, list(scene["nodes"]), scene.get("edges") or [], grid),
                                     colors=WALL, linewidths=2.2, capstyle="round", zorder=1))
    handles: list = [Rectangle((0, 0), 1, 1, facecolor=FREE, edgecolor=WALL, label="free space / walls")]

    agent = np.asarray(ep.agent["positions"], dtype=float).reshape(-1, 3)[:, [0, 2]]
    if len(agent) > 1:
        t = np.arange(len(agent))
        lc = LineCollection(np.stack([agent[:-1], agent[1:]], axis=1), cmap=AGENT_CMAP, linewidths=2.6, zorder=4)
        lc.set_array(t[:-1].astype(float))
        lc.set_clim(0, max(1, len(agent) - 1))
        ax.add_collection(lc)
        if colorbar:
            cb = ax.figure.colorbar(lc, ax=ax, fraction=0.046, pad=0.03, shrink=0.8)
            cb.set_label("agent step", fontsize=8)
            cb.ax.tick_params(labelsize=7)
    if len(agent):
        ax.scatter(*agent[0], s=70, marker="s", c="white", edgecolors="k", zorder=6)
        ax.scatter(*agent[-1], s=90, marker="X", c="white", edgecolors="k", zorder=6)
        handles += [Line2D([], [], color="#21918c", lw=2.6, label="agent path (colour = time)"),
                    Line2D([], [], ls="", marker="s", mfc="white", mec="k", ms=7, label="agent start"),
                    Line2D([], [], ls="", marker="X", mfc="white", mec="k", ms=8, label="agent end")]
    for i, track in enumerate(ep.attackers):
        p = np.asarray(track.get("positions", []), dtype=float).reshape(-1, 3)[:, [0, 2]]
        if not len(p):
            continue
        color = ATTACKER_COLORS[i % len(ATTACKER_COLORS)]
        vol = np.asarray(track.get("volumes", [0] * len(p)), dtype=float)[: len(p)]
        ax.plot(p[:, 0], p[:, 1], ":", color=color, lw=1.0, zorder=3)
        ax.scatter(p[:, 0], p[:, 1], s=_size(vol), c=color, alpha=0.45, edgecolors=color, linewidths=0.5, zorder=3)
        handles.append(Line2D([], [], ls=":", marker="o", color=color, alpha=0.7, label=f"attacker {i} positions"))
    if ep.attackers:
        handles += volume_legend()
    g = np.asarray(ep.goal_position, dtype=float)
    ax.scatter(g[0], g[2], s=260, marker="*", c="gold", edgecolors="k", zorder=7)
    handles.append(Line2D([], [], ls="", marker="*", mfc="gold", mec="k", ms=13, label="goal (sound source)"))

    lo, hi = xz.min(0) - grid, xz.max(0) + grid
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])  # z grows downwards, as SoundSpaces' maps
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    m = ep.metrics
    score = "  ".join(f"{k} {float(m[k]):.2f}" for k in ("success", "spl") if m.get(k) is not None)
    ax.set_title(f"{ep.env}: {score}", fontsize=9)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=7, frameon=False)


def volume_legend() -> list:
    """Legend entries saying what the attacker's marker size means (quiet, half, full volume)."""
    from matplotlib.lines import Line2D

    return [Line2D([], [], ls="", marker="o", color="#777777", alpha=0.5, ms=float(np.sqrt(_size(np.array([v]))[0])),
                   label=f"volume V={v / VOLUME_LEVELS:.1f}") for v in (0, VOLUME_LEVELS // 2, VOLUME_LEVELS)]


def _size(vol_index: np.ndarray) -> np.ndarray:
    """Marker area (points²) for a volume index 0..10: area grows with loudness, a silent step still shows."""
    return 12.0 + 14.0 * vol_index
