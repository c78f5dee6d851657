"""Writers for the SoundSpaces 1.0 files of one scene (paths, WAVs, points, graph, pickles, gzipped JSON)."""

from __future__ import annotations

import gzip
import io
import json
import os
import pickle
import tempfile
from pathlib import Path

import networkx as nx
import numpy as np
from scipy.io import wavfile

from ...atomic import atomic_write_bytes
from ..rirfile import read_wav_samples, ulaw_wav_bytes
from .floorplan import FloorPlan, sim_position
from .presets import Y_OFFSET

FLOORPLAN_FILE = "saavn_floorplan.json"   # extra file next to points.txt; the SoundSpaces loader ignores it


def rir_path(root: Path, dataset: str, scene: str, azimuth: int, receiver: int, source: int) -> Path:
    return Path(root) / "binaural_rirs" / dataset / scene / str(int(azimuth)) / f"{int(receiver)}_{int(source)}.wav"


def wav_bytes(data: np.ndarray, sr: int) -> bytes:
    buf = io.BytesIO()
    wavfile.write(buf, sr, data)
    return buf.getvalue()


def write_replace(path: Path, data: bytes) -> None:
    """Temp file + rename without fsync: readers never see a partial file (bulk RIRs; durability comes from the
    scene's completion mark, written with a full atomic write after everything else)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def rir_bytes(rir: np.ndarray, sr: int, fmt: str = "f32") -> bytes:
    if fmt == "ulaw":
        return ulaw_wav_bytes(rir, sr)
    if fmt != "f32":
        raise ValueError(f"unknown RIR format {fmt!r} (f32 or ulaw)")
    return wav_bytes(np.ascontiguousarray(rir, dtype=np.float32), sr)


def batch_order(rirs: dict) -> list:
    """Write order of a batch: the key :func:`batch_marker` names comes last, so its file existing means the whole
    batch is on disk (each file is renamed into place only when complete)."""
    return sorted(rirs, key=lambda k: (k[1], k[0]))


def batch_marker(n_nodes: int) -> tuple[int, int]:
    """(receiver, azimuth) of the last file a source batch writes."""
    return (n_nodes - 1, 270)


def write_rirs(root: Path, dataset: str, scene: str, source: int, rirs: dict, sr: int, fmt: str = "f32") -> int:
    """Write one source's batch {(receiver, azimuth): (T, 2)} (the marker file last); returns bytes written."""
    total = 0
    for receiver, azimuth in batch_order(rirs):
        data = rir_bytes(rirs[(receiver, azimuth)], sr, fmt)
        write_replace(rir_path(root, dataset, scene, azimuth, receiver, source), data)
        total += len(data)
    return total


def read_rir(path: Path) -> np.ndarray:
    _, data = read_wav_samples(path)
    if np.issubdtype(data.dtype, np.integer):
        data = data.astype(np.float32) / float(np.iinfo(data.dtype).max)
    return np.asarray(data, dtype=np.float32).reshape(-1, 2)


def gz_json(obj) -> bytes:
    # mtime=0 keeps the bytes a function of the content only (same seed -> same files)
    return gzip.compress(json.dumps(obj).encode(), compresslevel=6, mtime=0)


def write_metadata(root: Path, dataset: str, plan: FloorPlan, extra: dict) -> nx.Graph:
    folder = Path(root) / "metadata" / dataset / plan.name
    off = Y_OFFSET[dataset]
    lines, graph = [], nx.Graph()
    for i in range(len(plan.nodes)):
        x, y, z = sim_position(plan, i)
        # mesh frame = (x, -z, y + offset), the inverse of SoundSpaces' (x, z - offset, -y)
        lines.append(f"{i}\t{x!r}\t{(-z if z != 0 else 0.0)!r}\t{(y + off)!r}")
        graph.add_node(i, point=(x, y, z))
    graph.add_edges_from(plan.edges)
    atomic_write_bytes(folder / "points.txt", ("\n".join(lines) + "\n").encode())
    atomic_write_bytes(folder / "graph.pkl", pickle.dumps(graph, protocol=4))
    atomic_write_bytes(folder / FLOORPLAN_FILE, json.dumps({**plan.to_json(), **extra}, indent=1).encode())
    return graph


def write_observations(root: Path, dataset: str, scene: str, obs: dict) -> None:
    atomic_write_bytes(Path(root) / "scene_observations" / dataset / f"{scene}.pkl", pickle.dumps(obs, protocol=4))


def load_floorplan(root: Path, dataset: str, scene: str) -> tuple[FloorPlan, dict]:
    d = json.loads((Path(root) / "metadata" / dataset / scene / FLOORPLAN_FILE).read_text())
    return FloorPlan.from_json(d), d
