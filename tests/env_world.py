"""A hand-built in-memory world for the environment tests: grid graphs via ``Scene.from_graph``, deterministic
synthetic binaural RIRs, a small sound bank and hand-written episodes."""

from __future__ import annotations

import networkx as nx
import numpy as np

from saavn_common.data import Episode, Scene, SoundBank
from saavn_common.data.layout import quaternion_from_theta
from saavn_common.env.sim import EnvSource

SR = 16000


def grid_graph(rows: int, cols: int, grid: float = 1.0, missing_edges=()) -> nx.Graph:
    """Node ``r * cols + c`` at sim-frame (c·grid, 0, r·grid); edges between 4-neighbours except ``missing_edges``."""
    g = nx.Graph()
    for r in range(rows):
        for c in range(cols):
            g.add_node(r * cols + c, point=(c * grid, 0.0, r * grid))
    for r in range(rows):
        for c in range(cols):
            n = r * cols + c
            if c + 1 < cols:
                g.add_edge(n, n + 1)
            if r + 1 < rows:
                g.add_edge(n, n + cols)
    g.remove_edges_from(missing_edges)
    return g


def synthetic_rir(receiver: int, source: int, azimuth: int, sr: int = SR, length: float = 0.1) -> np.ndarray:
    """Deterministic decaying binaural RIR; differs per (receiver, source, azimuth)."""
    rng = np.random.default_rng(receiver * 1_000_003 + source * 1009 + azimuth)
    n = int(sr * length)
    decay = np.exp(-np.arange(n) / (0.02 * sr))[:, None]
    rir = rng.standard_normal((n, 2)) * decay * 0.1
    rir[0] += 1.0 / (1 + abs(receiver - source))  # direct path
    return rir.astype(np.float32)


def observation(node: int, theta: int) -> dict:
    return {"depth": np.full((8, 8, 1), (node % 10) / 10 + theta / 3600, np.float32),
            "rgb": np.full((8, 8, 3), node % 256, np.uint8)}


def sound_bank(sr: int = SR) -> SoundBank:
    t = np.arange(sr) / sr
    clips = {
        "telephone": (sr, (0.5 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)),
        "person6": (sr, (0.3 * np.sin(2 * np.pi * 220 * t) * np.sin(2 * np.pi * 3 * t)).astype(np.float32)),
        "birds": (sr, (0.2 * np.random.default_rng(1).standard_normal(sr)).astype(np.float32)),
        "fan": (sr, (0.4 * np.sign(np.sin(2 * np.pi * 90 * t))).astype(np.float32)),
    }
    return SoundBank.from_waveforms(clips, unheard=["fan"], person=["person6"])


def make_scene(name: str = "grid", rows: int = 3, cols: int = 3, grid: float = 1.0, missing_edges=(),
               sr: int = SR) -> Scene:
    return Scene.from_graph(name, grid_graph(rows, cols, grid, missing_edges), grid,
                            rir_fn=lambda r, s, a: synthetic_rir(r, s, a, sr), obs_fn=observation)


def episode(scene: Scene, start: int, theta: int, goal: int, sound: str = "telephone", eid: str = "0") -> Episode:
    return Episode(eid, scene.name, tuple(scene.positions[start]), tuple(quaternion_from_theta(theta)),
                   tuple(scene.positions[goal]), sound, scene.geodesic_distance(start, goal), -1, {})


def source(episodes=None, rows: int = 3, cols: int = 3, sr: int = SR, **kw) -> EnvSource:
    scene = make_scene(rows=rows, cols=cols, sr=sr, **kw)
    eps = episodes(scene) if episodes is not None else [episode(scene, 0, 0, rows * cols - 1)]
    return EnvSource.from_scenes([scene], sound_bank(sr), sr, eps)


def nine_node_world() -> EnvSource:
    """A 3×3 grid with 40×40 depth, synthetic RIRs and four episodes: small enough for trainer/learner tests."""

    def obs_fn(node: int, theta: int) -> dict:
        return {"depth": np.full((40, 40, 1), (node % 10) / 10 + theta / 3600, np.float32)}

    scene = Scene.from_graph("grid", grid_graph(3, 3), 1.0, rir_fn=lambda r, s, a: synthetic_rir(r, s, a),
                             obs_fn=obs_fn)
    eps = [episode(scene, s, 0, g, eid=str(i)) for i, (s, g) in enumerate([(0, 8), (2, 6), (4, 0), (7, 1)])]
    return EnvSource.from_scenes([scene], sound_bank(), 16000, eps)
