"""Multi-room floor plans: rooms from a binary space partition, thick interior walls, one doorway per room link.

Plan frame: metres, x right, y "north", floor at height 0 — this is the SoundSpaces *mesh* frame (z up), so the
simulator frame is (x, height - offset, -y). The house interior spans [0, nx*g] x [0, ny*g] where g is the grid
size; navigable nodes sit at the centres of the g x g lattice cells, walls are centred on lattice lines (0.2 m
thick), and doors join rooms along a random spanning tree of the room adjacency so the free space is simply
connected — one polygon, which is what pyroomacoustics' non-convex room needs.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

CELL = 0.1        # raster resolution (m); walls are 2 cells thick
PAD = 2           # raster cells of solid margin around the house


@dataclass
class Room:
    rect: tuple[int, int, int, int]          # lattice cells (x0, y0, x1, y1), exclusive upper bounds
    absorption: float                         # wall energy absorption
    wall_rgb: tuple[float, float, float]
    floor_rgb: tuple[float, float, float]
    texture: int                              # 0 plain, 1 vertical stripes, 2 horizontal bands, 3 tiles
    texture_freq: float                       # pattern repeats per metre


@dataclass
class FloorPlan:
    name: str
    grid: float
    nx: int
    ny: int
    wall_height: float
    ear_height: float
    rooms: list[Room]
    doors: list[tuple[int, int, int, int]]    # raster cell rects (ix0, iy0, ix1, iy1) opened in walls
    floor_absorption: float
    ceiling_absorption: float
    nodes: np.ndarray = field(default=None)   # (n, 2) plan xy of node i
    edges: list[tuple[int, int]] = field(default_factory=list)
    polygon: np.ndarray = field(default=None)  # (m, 2) CCW corners of the free space
    polygon_rooms: list[int] = field(default_factory=list)  # room owning each polygon edge i -> i+1

    # ---- raster -------------------------------------------------------------------------------------------
    @property
    def cells_per_lattice(self) -> int:
        return int(round(self.grid / CELL))

    def raster(self) -> np.ndarray:
        """int16 (H, W) room id per 0.1 m cell, -1 = solid. Index [iy, ix]; cell ix covers x in [(ix-PAD)*CELL, ...)."""
        if getattr(self, "_raster", None) is not None:
            return self._raster
        r = self.cells_per_lattice
        grid = np.full((self.ny * r + 2 * PAD, self.nx * r + 2 * PAD), -1, dtype=np.int16)
        for i, room in enumerate(self.rooms):
            x0, y0, x1, y1 = room.rect
            grid[PAD + y0 * r + 1:PAD + y1 * r - 1, PAD + x0 * r + 1:PAD + x1 * r - 1] = i
        for ix0, iy0, ix1, iy1 in self.doors:
            # a door belongs to the room on its low side: the cell just before it
            owner = grid[iy0 - 1, ix0] if ix1 - ix0 > iy1 - iy0 else grid[iy0, ix0 - 1]
            grid[iy0:iy1, ix0:ix1] = owner
        self._raster = grid
        return grid

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised free-space test for plan points (..., 2)."""
        grid = self.raster()
        ix = np.floor(xy[..., 0] / CELL).astype(np.int64) + PAD
        iy = np.floor(xy[..., 1] / CELL).astype(np.int64) + PAD
        inside = (ix >= 0) & (iy >= 0) & (ix < grid.shape[1]) & (iy < grid.shape[0])
        out = np.zeros(ix.shape, dtype=bool)
        out[inside] = grid[iy[inside], ix[inside]] >= 0
        return out

    def segment_free(self, a: np.ndarray, b: np.ndarray, step: float = 0.02) -> bool:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self.is_free(a[None] * (1 - t) + b[None] * t).all())

    # ---- serialisation (the lazy RIR synthesiser rebuilds the acoustics from this) ------------------------
    def to_json(self) -> dict:
        return {
            "format": "saavn-floorplan-1", "name": self.name, "grid": self.grid, "nx": self.nx, "ny": self.ny,
            "cell": CELL, "pad": PAD, "wall_height": self.wall_height, "ear_height": self.ear_height,
            "floor_absorption": self.floor_absorption, "ceiling_absorption": self.ceiling_absorption,
            "rooms": [{"rect": list(r.rect), "absorption": r.absorption, "wall_rgb": list(r.wall_rgb),
                       "floor_rgb": list(r.floor_rgb), "texture": r.texture, "texture_freq": r.texture_freq}
                      for r in self.rooms],
            "doors": [list(d) for d in self.doors],
            "nodes": [[float(x), float(y)] for x, y in self.nodes],
            "edges": [list(e) for e in self.edges],
            "polygon": [[float(x), float(y)] for x, y in self.polygon],
            "polygon_rooms": list(self.polygon_rooms),
        }

    @classmethod
    def from_json(cls, d: dict) -> "FloorPlan":
        rooms = [Room(tuple(r["rect"]), r["absorption"], tuple(r["wall_rgb"]), tuple(r["floor_rgb"]),
                      r["texture"], r["texture_freq"]) for r in d["rooms"]]
        return cls(name=d["name"], grid=d["grid"], nx=d["nx"], ny=d["ny"], wall_height=d["wall_height"],
                   ear_height=d["ear_height"], rooms=rooms, doors=[tuple(x) for x in d["doors"]],
                   floor_absorption=d["floor_absorption"], ceiling_absorption=d["ceiling_absorption"],
                   nodes=np.asarray(d["nodes"], dtype=np.float64).reshape(-1, 2),
                   edges=[tuple(e) for e in d["edges"]],
                   polygon=np.asarray(d["polygon"], dtype=np.float64), polygon_rooms=list(d["polygon_rooms"]))


# ---- generation -------------------------------------------------------------------------------------------
def _split(rect, rng, min_cells: int, max_cells: int, out: list) -> None:
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    can_x, can_y = w >= 2 * min_cells, h >= 2 * min_cells
    big = max(w, h) > max_cells
    # split large rooms always, mid-size ones sometimes, so room sizes vary
    if not (can_x or can_y) or (not big and rng.random() < 0.35):
        out.append(rect)
        return
    along_x = can_x and (not can_y or w > h or (w == h and rng.random() < 0.5))
    if along_x:
        c = int(rng.integers(x0 + min_cells, x1 - min_cells + 1))
        _split((x0, y0, c, y1), rng, min_cells, max_cells, out)
        _split((c, y0, x1, y1), rng, min_cells, max_cells, out)
    else:
        c = int(rng.integers(y0 + min_cells, y1 - min_cells + 1))
        _split((x0, y0, x1, c), rng, min_cells, max_cells, out)
        _split((x0, c, x1, y1), rng, min_cells, max_cells, out)


def _shared_wall(a, b):
    """(axis, line, lo, hi) of the lattice segment shared by rects a and b, or None."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    if ax1 == bx0 or bx1 == ax0:
        lo, hi = max(ay0, by0), min(ay1, by1)
        if hi > lo:
            return ("x", ax1 if ax1 == bx0 else ax0, lo, hi)
    if ay1 == by0 or by1 == ay0:
        lo, hi = max(ax0, bx0), min(ax1, bx1)
        if hi > lo:
            return ("y", ay1 if ay1 == by0 else ay0, lo, hi)
    return None


def _colour(rng, sat: tuple[float, float], val: tuple[float, float]) -> tuple[float, float, float]:
    rgb = colorsys.hsv_to_rgb(float(rng.random()), float(rng.uniform(*sat)), float(rng.uniform(*val)))
    return tuple(round(c, 4) for c in rgb)


def trace_boundary(free: np.ndarray) -> list[np.ndarray]:
    """Closed CCW loops (cell-corner coordinates, y up = row index) around the True region of a raster."""
    H, W = free.shape
    nxt: dict[tuple[int, int], tuple[int, int]] = {}

    def add(a, b):
        if a in nxt:
            raise ValueError("pinched free space (two boundary edges leave one corner)")
        nxt[a] = b

    ys, xs = np.nonzero(free)
    f = np.pad(free, 1)
    for y, x in zip(ys.tolist(), xs.tolist()):
        if not f[y, x + 1]:          # below
            add((x, y), (x + 1, y))
        if not f[y + 1, x + 2]:      # right
            add((x + 1, y), (x + 1, y + 1))
        if not f[y + 2, x + 1]:      # above
            add((x + 1, y + 1), (x, y + 1))
        if not f[y + 1, x]:          # left
            add((x, y + 1), (x, y))
    loops = []
    while nxt:
        start = min(nxt)
        loop, p = [start], nxt.pop(start)
        while p != start:
            loop.append(p)
            p = nxt.pop(p)
        pts = np.asarray(loop, dtype=np.int64)
        # drop collinear corners
        prev, nextp = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
        cross = (pts[:, 0] - prev[:, 0]) * (nextp[:, 1] - pts[:, 1]) - (pts[:, 1] - prev[:, 1]) * (nextp[:, 0] - pts[:, 0])
        loops.append(pts[cross != 0])
    return loops


def generate_floorplan(name: str, preset, rng: np.random.Generator, ear_height: float) -> FloorPlan:
    """A random house for ``preset``; retries internally until the free space is one simply connected polygon."""
    for _ in range(50):
        plan = _try_generate(name, preset, rng, ear_height)
        if plan is not None:
            return plan
    raise RuntimeError(f"could not generate a valid floor plan for {name}")


def _try_generate(name, preset, rng, ear_height) -> FloorPlan | None:
    (xmin, xmax), (ymin, ymax) = preset.house_cells
    nx_, ny_ = int(rng.integers(xmin, xmax + 1)), int(rng.integers(ymin, ymax + 1))
    rects: list = []
    _split((0, 0, nx_, ny_), rng, preset.min_room_cells, preset.max_room_cells, rects)
    if len(rects) >= 4 and rng.random() < preset.notch_prob:
        corners = [i for i, (x0, y0, x1, y1) in enumerate(rects) if (x0 == 0 or x1 == nx_) and (y0 == 0 or y1 == ny_)]
        if corners:
            rects.pop(int(rng.choice(corners)))
    if len(rects) < 2:
        return None
    door_w = max(1, int(round(0.9 / preset.grid_size)))
    # random spanning tree over rooms that share a wall long enough for a door
    links = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            s = _shared_wall(rects[i], rects[j])
            if s is not None and s[3] - s[2] >= door_w:
                links.append((float(rng.random()), i, j, s))
    links.sort(key=lambda t: t[0])
    uf = list(range(len(rects)))

    def find(a):
        while uf[a] != a:
            uf[a] = uf[uf[a]]
            a = uf[a]
        return a

    doors = []
    for _, i, j, (axis, line, lo, hi) in links:
        if find(i) == find(j):
            continue
        uf[find(i)] = find(j)
        k = int(rng.integers(lo, hi - door_w + 1))
        doors.append(door_cells(preset.grid_size, axis, line, k, door_w))
    if len(doors) != len(rects) - 1:
        return None  # rooms not all joinable
    rooms = []
    for rect in rects:
        rooms.append(Room(rect=tuple(int(v) for v in rect), absorption=round(float(rng.uniform(0.08, 0.45)), 4),
                          wall_rgb=_colour(rng, (0.15, 0.6), (0.5, 0.95)),
                          floor_rgb=_colour(rng, (0.2, 0.7), (0.25, 0.6)),
                          texture=int(rng.integers(0, 4)), texture_freq=round(float(rng.uniform(1.0, 4.0)), 3)))
    plan = FloorPlan(name=name, grid=preset.grid_size, nx=nx_, ny=ny_, wall_height=preset.wall_height,
                     ear_height=ear_height, rooms=rooms, doors=doors,
                     floor_absorption=round(float(rng.uniform(0.05, 0.3)), 4),
                     ceiling_absorption=round(float(rng.uniform(0.1, 0.5)), 4))
    if not finish_plan(plan, preset.min_component):
        return None
    return plan


def door_cells(grid: float, axis: str, line: int, start: int, width: int) -> tuple[int, int, int, int]:
    """Raster rect of a door through the wall on lattice line ``line`` (x = line if axis 'x'), lattice
    cells [start, start + width) along the wall; shrunk by the wall half-thickness so it never meets a junction."""
    r = int(round(grid / CELL))
    a0, a1 = PAD + start * r + 1, PAD + (start + width) * r - 1
    w0, w1 = PAD + line * r - 1, PAD + line * r + 1
    return (w0, a0, w1, a1) if axis == "x" else (a0, w0, a1, w1)


def finish_plan(plan: FloorPlan, min_component: int) -> bool:
    """Trace the free-space polygon, assign wall materials and build the navigation graph; False if invalid."""
    plan._raster = None
    grid = plan.raster()
    try:
        loops = trace_boundary(grid >= 0)
    except ValueError:
        return False
    if len(loops) != 1:
        return False
    poly = loops[0]
    plan.polygon = np.round((poly - PAD).astype(np.float64) * CELL, 6)
    owners = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        # the room of the free cell on the left of edge a -> b
        mx, my = (a + b) / 2.0
        dx, dy = np.sign(b - a)
        if dy == 0:
            cx, cy = int(np.floor(mx)), (int(a[1]) if dx > 0 else int(a[1]) - 1)
        else:
            cx, cy = (int(a[0]) - 1 if dy > 0 else int(a[0])), int(np.floor(my))
        owners.append(int(grid[cy, cx]))
    if min(owners) < 0:
        return False
    plan.polygon_rooms = owners
    _build_graph(plan, min_component)
    return len(plan.nodes) >= 2


def _build_graph(plan: FloorPlan, min_component: int) -> None:
    g = plan.grid
    cand = []
    for room in plan.rooms:
        x0, y0, x1, y1 = room.rect
        for ix in range(x0, x1):
            for iy in range(y0, y1):
                cand.append((ix, iy))
    cand.sort()
    index = {c: i for i, c in enumerate(cand)}
    xy = np.array([[(ix + 0.5) * g, (iy + 0.5) * g] for ix, iy in cand])
    graph = nx.Graph()
    graph.add_nodes_from(range(len(cand)))
    for (ix, iy), i in index.items():
        for nb in ((ix + 1, iy), (ix, iy + 1)):
            j = index.get(nb)
            if j is not None and plan.segment_free(xy[i], xy[j]):
                graph.add_edge(i, j)
    keep = set()
    for comp in nx.connected_components(graph):
        if len(comp) >= min_component:
            keep |= comp
    if not keep:
        plan.nodes, plan.edges = np.zeros((0, 2)), []
        return
    # drop components too small to navigate; renumber nodes contiguously
    old = sorted(keep)
    new_of = {o: n for n, o in enumerate(old)}
    plan.nodes = xy[old]
    plan.edges = sorted((min(new_of[a], new_of[b]), max(new_of[a], new_of[b]))
                        for a, b in graph.edges() if a in new_of and b in new_of)


def sim_position(plan: FloorPlan, node: int) -> tuple[float, float, float]:
    """Simulator-frame (x, y, z) of a node, rounded to 2 decimals like SoundSpaces' position keys."""
    x, y = plan.nodes[node]
    return (round(float(x), 2), 0.0, round(float(-y), 2))
