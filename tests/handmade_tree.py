"""Write a small SoundSpaces-1.0 tree by hand, the way the original release lays it out (numpy 'point's in the
pickled graph, mesh-frame points.txt, partial RIRs), independently of saavn's generator."""

from __future__ import annotations

import gzip
import json
import pickle
from pathlib import Path

import networkx as nx
import numpy as np
from scipy.io import wavfile

from saavn_common.data import layout


def write_tree(root: Path, dataset: str = "mp3d", scene: str = "sceneA", side: int = 4,
               skip_rirs: frozenset[tuple[int, int, int]] = frozenset()) -> dict:
    """A side×side grid scene; every RIR written except those in ``skip_rirs`` (receiver, source, azimuth)."""
    grid = layout.GRID_SIZE[dataset]
    sr = layout.SAMPLE_RATE[dataset]
    g = nx.Graph()
    sim = []
    for i in range(side):
        for j in range(side):
            n = i * side + j
            p = np.array([0.3 + i * grid, 0.0, -1.2 + j * grid])  # sim frame; floor at y = 0
            sim.append(p)
            g.add_node(n, point=p)
    for i in range(side):
        for j in range(side):
            n = i * side + j
            if i + 1 < side:
                g.add_edge(n, n + side)
            if j + 1 < side:
                g.add_edge(n, n + 1)
    mdir = layout.metadata_dir(root, dataset, scene)
    mdir.mkdir(parents=True)
    mesh = layout.sim_to_mesh(np.array(sim), dataset)
    with open(mdir / "points.txt", "w") as fh:
        for n, (x, y, z) in enumerate(mesh):
            fh.write(f"{n}\t{x}\t{y}\t{z}\n")
    with open(mdir / "graph.pkl", "wb") as fh:
        pickle.dump(g, fh)
    rng = np.random.default_rng(0)
    for az in layout.THETAS:
        d = layout.rir_dir(root, dataset, scene) / str(az)
        d.mkdir(parents=True)
        for r in g.nodes:
            for s in g.nodes:
                if (r, s, az) in skip_rirs:
                    continue
                rir = (rng.standard_normal((64, 2)) * np.exp(-np.arange(64) / 10)[:, None]).astype(np.float32)
                wavfile.write(d / f"{r}_{s}.wav", sr, rir)
    obs = {(n, t): {"rgb": np.full((8, 8, 3), n, np.uint8), "depth": np.full((8, 8, 1), t / 360, np.float32)}
           for n in g.nodes for t in layout.THETAS}
    opath = layout.observations_path(root, dataset, scene)
    opath.parent.mkdir(parents=True)
    with open(opath, "wb") as fh:
        pickle.dump(obs, fh)
    sdir = layout.sounds_dir(root)
    sdir.mkdir(parents=True)
    t = np.arange(44100) / 44100
    wavfile.write(sdir / "telephone.wav", 44100, (0.5 * np.sin(2 * np.pi * 440 * t)).astype(np.float32))
    wavfile.write(sdir / "person6.wav", 44100, (0.3 * np.sin(2 * np.pi * 220 * t) * 32767).astype(np.int16))
    eps = []
    start, goal = 0, side * side - 1
    for k, theta in enumerate((0, 90)):
        eps.append({
            "episode_id": str(k), "scene_id": f"{scene}/{scene}.glb",
            "start_position": [float(v) for v in sim[start]], "start_rotation": layout.quaternion_from_theta(theta),
            "goals": [{"position": [float(v) for v in sim[goal]], "radius": 1e-5}],
            "info": {"geodesic_distance": 2 * (side - 1) * grid, "num_action": 2 * side, "sound": "telephone"},
        })
    split = "test_telephone"
    content = layout.content_file(root, dataset, "v1", split, scene)
    content.parent.mkdir(parents=True)
    with gzip.open(layout.split_file(root, dataset, "v1", split), "wt") as fh:
        json.dump({"episodes": []}, fh)
    with gzip.open(content, "wt") as fh:
        json.dump({"episodes": eps}, fh)
    return {"graph": g, "sim": np.array(sim), "scene": scene, "dataset": dataset, "sr": sr}
