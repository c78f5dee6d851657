"""The SoundSpaces 1.0 on-disk layout: paths, coordinate transforms, position keys.

Single source of truth for where things live under a data root (see shared/reference/soundspaces-format.md);
both the loader and the procedural generator import it so they can never disagree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DATASETS = ("replica", "mp3d")
# mesh frame → simulator frame: (x, z - offset, -y); the offset is the dataset's floor height.
Y_OFFSET = {"replica": 1.5528907, "mp3d": 1.5}
SAMPLE_RATE = {"replica": 44100, "mp3d": 16000}
GRID_SIZE = {"replica": 0.5, "mp3d": 1.0}
THETAS = (0, 90, 180, 270)
MANIFEST = "manifest.json"


def check_dataset(dataset: str) -> None:
    from ..errors import DataError

    if dataset not in DATASETS:
        raise DataError(f"unknown dataset '{dataset}' (expected one of: {', '.join(DATASETS)})")


def mesh_to_sim(points: np.ndarray, dataset: str) -> np.ndarray:
    """(N, 3) mesh-frame points (as in points.txt) → simulator frame, exactly as SoundSpaces' load_metadata."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], p[:, 2] - Y_OFFSET[dataset], -p[:, 1]], axis=1)


def sim_to_mesh(points: np.ndarray, dataset: str) -> np.ndarray:
    """Inverse of :func:`mesh_to_sim` (used by the generator to write points.txt)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1] + Y_OFFSET[dataset]], axis=1)


def position_key(xyz) -> str:
    """SoundSpaces' position encoding used to match positions to graph nodes."""
    x, y, z = (float(v) for v in xyz)
    return "{:.2f}_{:.2f}_{:.2f}".format(x, y, z)


def azimuth_of(theta: int) -> int:
    """RIR folder for an agent rotation angle θ (degrees about +Y)."""
    return (-int(theta)) % 360


def orientation_of(theta: int) -> int:
    """Heading (degrees in the x-z plane, atan2(dz, dx)) that MOVE_FORWARD follows for rotation angle θ."""
    return (270 - int(theta)) % 360


def metadata_dir(root: Path, dataset: str, scene: str) -> Path:
    return Path(root) / "metadata" / dataset / scene


def rir_dir(root: Path, dataset: str, scene: str) -> Path:
    return Path(root) / "binaural_rirs" / dataset / scene


def rir_path(root: Path, dataset: str, scene: str, azimuth: int, receiver: int, source: int) -> Path:
    return rir_dir(root, dataset, scene) / str(int(azimuth)) / f"{int(receiver)}_{int(source)}.wav"


def observations_path(root: Path, dataset: str, scene: str) -> Path:
    return Path(root) / "scene_observations" / dataset / f"{scene}.pkl"


def sounds_dir(root: Path) -> Path:
    return Path(root) / "sounds" / "1s_all"


def episodes_root(root: Path, dataset: str) -> Path:
    return Path(root) / "datasets" / dataset


def split_dir(root: Path, dataset: str, version: str, split: str) -> Path:
    return episodes_root(root, dataset) / version / split


def split_file(root: Path, dataset: str, version: str, split: str) -> Path:
    return split_dir(root, dataset, version, split) / f"{split}.json.gz"


def content_file(root: Path, dataset: str, version: str, split: str, scene: str) -> Path:
    return split_dir(root, dataset, version, split) / "content" / f"{scene}.json.gz"


def theta_from_quaternion(q) -> int:
    """Rotation angle θ ∈ {0, 90, 180, 270} of a quaternion [x, y, z, w] about +Y."""
    x, y, z, w = (float(v) for v in q)
    deg = np.degrees(2.0 * np.arctan2(y, w))
    return int(round(deg / 90.0)) % 4 * 90


def quaternion_from_theta(theta: int) -> list[float]:
    half = np.radians(float(theta)) / 2.0
    return [0.0, float(np.sin(half)), 0.0, float(np.cos(half))]
