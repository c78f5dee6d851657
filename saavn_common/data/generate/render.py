"""Pinhole renders of a floor plan per (node, theta): raycast depth and per-room textured RGB (90 degree HFOV).

Depth is the camera z-depth (like Habitat's depth sensor) normalised to [0, 1] over 10 m. Walls are floor to
ceiling, so each image column needs one horizontal raycast; rows then hit the wall, the floor or the ceiling.
"""

from __future__ import annotations

import numpy as np

from .floorplan import CELL, PAD, FloorPlan

MAX_DEPTH = 10.0
STEP = 0.02            # raymarch step (m); walls are 0.2 m thick so no ray tunnels through
CAMERA_HEIGHT = 1.5
CEILING_RGB = np.array([0.92, 0.92, 0.9])


def _march(plan: FloorPlan, origins: np.ndarray, dirs: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal distance to the first solid cell and the room id just before it, per ray."""
    grid = plan.raster()
    steps = np.arange(1, int(max_dist / STEP) + 1) * STEP
    dist = np.full(len(origins), max_dist)
    room = np.zeros(len(origins), dtype=np.int64)
    for c0 in range(0, len(origins), 4096):
        o, d = origins[c0:c0 + 4096], dirs[c0:c0 + 4096]
        pts = o[:, None, :] + d[:, None, :] * steps[None, :, None]
        ix = np.clip(np.floor(pts[..., 0] / CELL).astype(np.int64) + PAD, 0, grid.shape[1] - 1)
        iy = np.clip(np.floor(pts[..., 1] / CELL).astype(np.int64) + PAD, 0, grid.shape[0] - 1)
        ids = grid[iy, ix]
        solid = ids < 0
        hit = solid.any(axis=1)
        first = np.where(hit, solid.argmax(axis=1), len(steps) - 1)
        dist[c0:c0 + 4096] = np.where(hit, steps[first], max_dist)
        before = np.maximum(first - 1, 0)
        r = ids[np.arange(len(o)), before]
        o_ix = np.floor(o[:, 0] / CELL).astype(np.int64) + PAD
        o_iy = np.floor(o[:, 1] / CELL).astype(np.int64) + PAD
        room[c0:c0 + 4096] = np.where(r >= 0, r, grid[o_iy, o_ix])
    return dist, room


def render_node(plan: FloorPlan, node: int, theta: int, size: int) -> dict[str, np.ndarray]:
    return render_all(plan, [node], [theta], size)[(node, theta)]


def _column_rays(plan: FloorPlan, nodes, thetas, size: int) -> tuple[list, np.ndarray, np.ndarray]:
    """(keys, origins, directions) of every image column of every (node, theta) view (90 degree HFOV)."""
    u = 2.0 * (np.arange(size) + 0.5) / size - 1.0          # column: left -> right
    keys, origins, dirs = [], [], []
    for n in nodes:
        for th in thetas:
            a = np.radians(th)
            fwd = np.array([-np.sin(a), np.cos(a)])
            right = np.array([np.cos(a), np.sin(a)])
            d = fwd[None] + u[:, None] * right[None]
            keys.append((int(n), int(th)))
            origins.append(np.repeat(plan.nodes[n][None], size, axis=0))
            dirs.append(d)
    return keys, np.concatenate(origins), np.concatenate(dirs)


def render_all(plan: FloorPlan, nodes, thetas, size: int) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    cam_h = min(CAMERA_HEIGHT, plan.wall_height - 0.1)
    H = plan.wall_height
    v = 1.0 - 2.0 * (np.arange(size) + 0.5) / size          # row: top -> bottom
    keys, origins, dirs = _column_rays(plan, nodes, thetas, size)
    norm = np.linalg.norm(dirs, axis=1)
    unit = dirs / norm[:, None]
    hdist, wall_room = _march(plan, origins, unit, MAX_DEPTH * np.sqrt(2.0) + 0.5)
    t_wall = (hdist / norm).reshape(len(keys), size)           # z-depth of the wall per column
    with np.errstate(divide="ignore"):
        t_plane = np.where(v < 0, cam_h / -v, np.where(v > 0, (H - cam_h) / np.maximum(v, 1e-9), np.inf))
    floor_rgb = np.array([r.floor_rgb for r in plan.rooms])
    wall_rgb = np.array([r.wall_rgb for r in plan.rooms])
    tex = np.array([r.texture for r in plan.rooms])
    freq = np.array([r.texture_freq for r in plan.rooms])
    grid = plan.raster()
    out = {}
    for k, key in enumerate(keys):
        tw = t_wall[k][None, :]                                 # (1, S)
        tp = t_plane[:, None]                                   # (S, 1)
        is_wall = tw <= tp
        depth = np.minimum(tw, tp)
        sl = slice(k * size, (k + 1) * size)
        # hit points in the plan and their heights
        hx = origins[sl, 0][None] + dirs[sl, 0][None] * depth
        hy = origins[sl, 1][None] + dirs[sl, 1][None] * depth
        hz = cam_h + depth * v[:, None]
        wr = wall_room[sl][None, :].repeat(size, axis=0)
        along = hx + hy
        pattern = np.ones((size, size))
        t_k = tex[wr]
        f_k = freq[wr]
        pattern = np.where(t_k == 1, 0.85 + 0.15 * np.sign(np.sin(2 * np.pi * f_k * along)), pattern)
        pattern = np.where(t_k == 2, 0.85 + 0.15 * np.sign(np.sin(2 * np.pi * f_k * hz)), pattern)
        pattern = np.where(t_k == 3, 0.8 + 0.2 * ((np.floor(along * f_k) + np.floor(hz * f_k)) % 2), pattern)
        wall_col = wall_rgb[wr] * pattern[..., None]
        fix = np.clip(np.floor(hx / CELL).astype(np.int64) + PAD, 0, grid.shape[1] - 1)
        fiy = np.clip(np.floor(hy / CELL).astype(np.int64) + PAD, 0, grid.shape[0] - 1)
        fr = grid[fiy, fix]
        fr = np.where(fr >= 0, fr, wr)
        tiles = 0.85 + 0.15 * ((np.floor(hx / 0.5) + np.floor(hy / 0.5)) % 2)
        floor_col = floor_rgb[fr] * tiles[..., None]
        plane_col = np.where((v[:, None] < 0)[..., None], floor_col, CEILING_RGB[None, None])
        col = np.where(is_wall[..., None], wall_col, plane_col)
        shade = 1.0 / (1.0 + 0.06 * depth)
        rgb = np.clip(col * shade[..., None] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        d = (np.clip(depth, 0.0, MAX_DEPTH) / MAX_DEPTH).astype(np.float32)[..., None]
        out[key] = {"rgb": rgb, "depth": d}
    return out
