"""Image sources of an extruded floor plan in numpy: the same paths pyroomacoustics' non-convex ISM finds, ~30x faster.

pyroomacoustics checks every image source against every microphone and every wall in C++ (10 700 order-2 images x
1 004 ears x 104 walls on an mp3d-like house: ~8 s a source, 70 % of the synthesis). Our houses are extrusions
(vertical full-height walls, one flat floor and ceiling), so a 3D path factorises: its plan projection is a 2D
specular path between the walls, and its floor/ceiling bounces only change the height of the image
(z_s, -z_s, 2H - z_s, 2H + z_s, z_s - 2H). We find the 2D paths with vectorised segment tests that discard most
(image, ear) pairs by the cheap reflection-point test before any obstruction test, then build each ear's RIR with
pyroomacoustics' own fractional-delay builder (``libroom.rir_builder``), amplitudes damping x ear gain / distance as in
``compute_ism_rir``. tests/test_generate_fastism.py compares it with pyroomacoustics on whole houses.
"""

from __future__ import annotations

import math

import numpy as np
import pyroomacoustics as pra
from pyroomacoustics import libroom

from .floorplan import FloorPlan

_EPS = 1e-7     # segment parameter margin: touching a wall at a path's own end point is no obstruction
_CHUNK = 1 << 19   # (image, ear) pairs tested per numpy pass (bounds the temporaries to a few tens of MB)


class Walls:
    """The plan's polygon edges a -> b (CCW, free space on the left) with inward normals and amplitude
    reflection coefficients sqrt(1 - absorption)."""

    def __init__(self, plan: FloorPlan) -> None:
        poly = np.asarray(plan.polygon, dtype=np.float64)
        self.a = poly
        self.b = np.roll(poly, -1, axis=0)
        d = self.b - self.a
        self.d = d
        n = np.stack([-d[:, 1], d[:, 0]], axis=1)
        self.n = n / np.linalg.norm(n, axis=1, keepdims=True)
        self.beta = np.sqrt(1.0 - np.array([plan.rooms[r].absorption for r in plan.polygon_rooms], np.float64))
        self.beta_floor = math.sqrt(1.0 - plan.floor_absorption)
        self.beta_ceiling = math.sqrt(1.0 - plan.ceiling_absorption)
        self.count = len(poly)

    def side(self, q: np.ndarray, w: np.ndarray | int) -> np.ndarray:
        """Signed distance of points ``q`` (..., 2) in front of (inside of) walls ``w``."""
        return np.sum((q - self.a[w]) * self.n[w], axis=-1)

    def reflect(self, q: np.ndarray, w: np.ndarray | int) -> np.ndarray:
        return q - 2.0 * self.side(q, w)[..., None] * self.n[w]


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _hit(p: np.ndarray, q: np.ndarray, a: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parameters (t along p->q, u along a->a+d) of the crossing of the two lines (inf where parallel)."""
    r = q - p
    den = _cross(r, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        ap = a - p
        t = _cross(ap, d) / den
        u = _cross(ap, r) / den
    return t, u


def _obstructed(walls: Walls, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n,) bool: segment p->q (n, 2) properly crosses some wall (end points excluded, wall ends included, as
    pyroomacoustics' BNDRY intersections)."""
    out = np.zeros(len(p), bool)
    step = max(1, _CHUNK // max(1, walls.count))
    wlo, whi = np.minimum(walls.a, walls.b) - 1e-6, np.maximum(walls.a, walls.b) + 1e-6
    for s in range(0, len(p), step):
        pp, qq = p[s:s + step], q[s:s + step]
        lo, hi = np.minimum(pp, qq), np.maximum(pp, qq)
        # only walls whose bounding box meets the segment's can cross it (most segments are short)
        near = ((lo[:, None, 0] <= whi[None, :, 0]) & (hi[:, None, 0] >= wlo[None, :, 0])
                & (lo[:, None, 1] <= whi[None, :, 1]) & (hi[:, None, 1] >= wlo[None, :, 1]))
        k, w = np.nonzero(near)
        t, u = _hit(pp[k], qq[k], walls.a[w], walls.d[w])
        hit = (t > _EPS) & (t < 1 - _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
        out[s + k[hit]] = True
    return out


def _reflection_points(walls: Walls, p: np.ndarray, img: np.ndarray, w: np.ndarray,
                       span: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where the segment p -> img crosses wall w (its specular reflection point) and whether it does (within the
    wall, or within ``span`` = (lo, hi) of its length when given)."""
    t, u = _hit(p, img, walls.a[w], walls.d[w])
    lo, hi = (0.0, 1.0) if span is None else span
    ok = (t > _EPS) & (t < 1 - _EPS) & (u >= lo) & (u <= hi) & (walls.side(p, w) > _EPS)
    x = p + np.nan_to_num(t)[..., None] * (img - p)
    return x, ok


def _beam_on_wall(walls: Walls, img: np.ndarray, wi: np.ndarray, wj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) along wall j (0..1) of the points inside the cone from ``img`` through wall i, beyond wall i
    (hi < lo: none). A little wider than exact (by the segment margin), so no path is lost to rounding."""
    ea, eb = walls.a[wi] - img, walls.b[wi] - img
    sigma = np.sign(_cross(ea, eb))
    q0, dq = walls.a[wj] - img, walls.d[wj]
    lo = np.zeros(len(wi))
    hi = np.ones(len(wi))
    # each constraint alpha + beta * u >= -tol on q(u) = a_j + u d_j
    for alpha, beta in ((sigma * _cross(ea, q0), sigma * _cross(ea, dq)),
                        (sigma * _cross(q0, eb), sigma * _cross(dq, eb)),
                        (np.sum((walls.a[wj] - walls.a[wi]) * walls.n[wi], axis=1),
                         np.sum(dq * walls.n[wi], axis=1))):
        tol = 1e-6 * (1.0 + np.abs(alpha) + np.abs(beta))
        with np.errstate(divide="ignore", invalid="ignore"):
            u = -(alpha + tol) / beta
        pos, neg = beta > 0, beta < 0
        lo = np.where(pos, np.maximum(lo, u), lo)
        hi = np.where(neg, np.minimum(hi, u), hi)
        flat = beta == 0
        hi = np.where(flat & (alpha < -tol), -1.0, hi)
    return lo - 1e-9, hi + 1e-9


def _order2(walls: Walls, w1: np.ndarray, img1: np.ndarray) -> tuple:
    """Order-2 candidates (wall j after wall i): (last walls, (first walls, first images), images, (lo, hi) spans)."""
    ii, jj = np.meshgrid(np.arange(len(w1)), np.arange(walls.count), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    wi, wj = w1[ii], jj
    # the first image lies in front of j and the two walls face each other
    keep = (wi != wj) & (walls.side(img1[ii], wj) > _EPS)
    keep &= np.maximum(walls.side(walls.a[wi], wj), walls.side(walls.b[wi], wj)) > _EPS
    keep &= np.maximum(walls.side(walls.a[wj], wi), walls.side(walls.b[wj], wi)) > _EPS
    ii, wi, wj = ii[keep], wi[keep], wj[keep]
    # beam test: the second reflection point lies where the cone from the first image through wall i meets
    # wall j; pairs whose cone misses wall j have no path at all, and for the rest only that part of j counts
    lo, hi = _beam_on_wall(walls, img1[ii], wi, wj)
    keep = hi >= lo
    ii, wi, wj, lo, hi = ii[keep], wi[keep], wj[keep], lo[keep], hi[keep]
    return wj, (wi, img1[ii]), walls.reflect(img1[ii], wj), (lo, hi)


def plan_paths(plan: FloorPlan, source_xy: np.ndarray, mics_xy: np.ndarray, max_order: int):
    """Every unobstructed 2D specular path of at most ``max_order`` wall reflections from the source to each ear.

    Returns (mic index, image xy, number of wall reflections, wall damping, last wall) arrays, one row per path
    (last wall: the wall of the reflection nearest the ear, -1 for the direct path)."""
    if max_order > 2:
        raise ValueError(f"the numpy image-source model handles ISM order <= 2, not {max_order}")
    walls = Walls(plan)
    s = np.asarray(source_xy, np.float64)
    m_xy = np.asarray(mics_xy, np.float64)
    M, W = len(m_xy), walls.count
    rows_mic, rows_img, rows_ord, rows_damp, rows_wall = [], [], [], [], []

    # order 0: the direct path
    vis = ~_obstructed(walls, m_xy, np.broadcast_to(s, m_xy.shape))
    idx = np.nonzero(vis)[0]
    rows_mic.append(idx), rows_img.append(np.broadcast_to(s, (len(idx), 2))), rows_ord.append(np.zeros(len(idx), int))
    rows_damp.append(np.ones(len(idx))), rows_wall.append(np.full(len(idx), -1))
    if max_order < 1:
        return tuple(np.concatenate(r) for r in (rows_mic, rows_img, rows_ord, rows_damp, rows_wall))

    # order 1: walls the source is in front of
    w1 = np.nonzero(walls.side(s, np.arange(W)) > _EPS)[0]
    img1 = walls.reflect(np.broadcast_to(s, (len(w1), 2)), w1)          # (K1, 2)
    seqs = [(w1, None, img1, None)]
    if max_order >= 2:
        seqs.append(_order2(walls, w1, img1))

    for last_wall, first, img, span in seqs:
        K = len(last_wall)
        if K == 0:
            continue
        step = max(1, _CHUNK // M)
        for k0 in range(0, K, step):
            kk = np.arange(k0, min(K, k0 + step))
            km, mm = np.meshgrid(kk, np.arange(M), indexing="ij")
            km, mm = km.ravel(), mm.ravel()
            x_last, ok = _reflection_points(walls, m_xy[mm], img[km], last_wall[km],
                                            None if span is None else (span[0][km], span[1][km]))
            km, mm, x_last = km[ok], mm[ok], x_last[ok]
            if first is None:
                legs = [(m_xy[mm], x_last), (x_last, np.broadcast_to(s, x_last.shape))]
            else:
                w_first, img_first = first
                x_first, ok = _reflection_points(walls, x_last, img_first[km], w_first[km])
                km, mm, x_last, x_first = km[ok], mm[ok], x_last[ok], x_first[ok]
                legs = [(m_xy[mm], x_last), (x_last, x_first), (x_first, np.broadcast_to(s, x_first.shape))]
            free = np.ones(len(km), bool)
            for p, q in legs:
                free[free] = ~_obstructed(walls, p[free], q[free])
            km, mm = km[free], mm[free]
            damp = walls.beta[last_wall[km]]
            if first is not None:
                damp = damp * walls.beta[first[0][km]]
            rows_mic.append(mm), rows_img.append(img[km]), rows_ord.append(np.full(len(km), 1 if first is None else 2))
            rows_damp.append(damp), rows_wall.append(last_wall[km])
    return tuple(np.concatenate(r) for r in (rows_mic, rows_img, rows_ord, rows_damp, rows_wall))


def ism_rirs(plan: FloorPlan, source: int, mic_xyz: np.ndarray, mic_facing_deg: np.ndarray, pattern_p: float,
             sample_rate: int, max_order: int) -> list[np.ndarray]:
    """Early (image-source) RIR of each ear microphone, float32, as ``compute_ism_rir`` builds it for pyroomacoustics'
    non-convex ISM: arrivals at distance / c + half the fractional-delay filter, amplitude damping x ear gain /
    distance; an ear with no path is one zero sample (as the caller's pyroomacoustics path)."""
    sx, sy = plan.nodes[source]
    zs, H = float(plan.ear_height), float(plan.wall_height)
    mic_xyz = np.asarray(mic_xyz, np.float64)
    mic, img2, order, damp2, wall = plan_paths(plan, (sx, sy), mic_xyz[:2].T, max_order)
    walls = Walls(plan)
    # pyroomacoustics counts a one-wall + one-floor/ceiling path twice when it meets the wall exactly at the
    # wall's edge with the floor/ceiling (ear and source equally far from the wall: both reflection orders pass its
    # visibility test); on a lattice that is common (an ear in line with the source), so we count it twice too
    edge = np.zeros(len(mic), bool)
    one = order == 1
    if one.any():
        d_mic = walls.side(mic_xyz[:2].T[mic[one]], wall[one])
        d_src = walls.side(np.array([sx, sy], np.float64), wall[one])
        edge[one] = np.abs(d_mic - d_src) < 1e-4
    bf, bc = walls.beta_floor, walls.beta_ceiling
    # vertical images: (extra order, height, damping)
    vert = [(0, zs, 1.0), (1, -zs, bf), (1, 2 * H - zs, bc), (2, 2 * H + zs, bf * bc), (2, zs - 2 * H, bf * bc)]
    m_all, x_all, z_all, a_all = [], [], [], []
    for k, z, b in vert:
        sel = order + k <= max_order
        twice = np.where(edge[sel] & (k == 1), 2.0, 1.0)
        m_all.append(mic[sel]), x_all.append(img2[sel]), z_all.append(np.full(int(sel.sum()), z))
        a_all.append(damp2[sel] * b * twice)
    mic = np.concatenate(m_all)
    pos = np.concatenate([np.concatenate(x_all), np.concatenate(z_all)[:, None]], axis=1)
    amp = np.concatenate(a_all)
    vec = pos - mic_xyz.T[mic]
    dist = np.linalg.norm(vec, axis=1)
    facing = np.radians(np.asarray(mic_facing_deg, np.float64))[mic]
    cos = (vec[:, 0] * np.cos(facing) + vec[:, 1] * np.sin(facing)) / dist
    amp = amp * (pattern_p + (1.0 - pattern_p) * cos) / dist
    c = pra.constants.get("c")
    fdl = pra.constants.get("frac_delay_length")
    fdl2 = fdl // 2
    lut = pra.constants.get("sinc_lut_granularity")
    time = dist / c + fdl2 / sample_rate
    out: list[np.ndarray] = []
    order_idx = np.argsort(mic, kind="stable")
    bounds = np.searchsorted(mic[order_idx], np.arange(mic_xyz.shape[1] + 1))
    for m in range(mic_xyz.shape[1]):
        sel = order_idx[bounds[m]:bounds[m + 1]]
        if len(sel) == 0:
            out.append(np.zeros(1, np.float32))
            continue
        t = time[sel]
        n = int(math.ceil(t.max() * sample_rate + fdl2 + 1)) + 1
        rir = np.zeros(n, np.float32)
        libroom.rir_builder(rir, t.astype(np.float32), amp[sel].astype(np.float32), sample_rate, fdl, lut, 1)
        out.append(rir)
    return out
