"""Binaural RIRs from pyroomacoustics' image-source method in the house's non-convex (multi-room) geometry.

One simulation per source node computes every receiver at once: each node carries four ear microphones at
0.09 m from the head centre along +x, +y, -x, -y (plan frame), each a cardioid facing outwards. For agent angle
theta the right ear points along plan azimuth theta and the left ear along theta + 180, so an agent that turns 180
degrees swaps its ears exactly. pyroomacoustics checks every image source for obstruction by the walls, so an
occluded source is heard only through reflection paths that pass the doorways.
"""

from __future__ import annotations

import numpy as np
import pyroomacoustics as pra
from pyroomacoustics.directivities import Cardioid, DirectionVector
from pyroomacoustics.simulation.ism import compute_ism_rir

from .floorplan import FloorPlan

EAR_OFFSET = 0.09        # m, head centre to each ear
TAIL_DB = -60.0          # trim the RIR where the remaining (backward-integrated) energy falls below this
MIC_AZIMUTHS = (0, 90, 180, 270)   # plan-frame facing of the four ear microphones of a node
THETAS = (0, 90, 180, 270)

pra.constants.set("num_threads", 1)   # we parallelise over sources ourselves


def azimuth_folder(theta: int) -> int:
    """SoundSpaces stores the RIR for agent angle theta under folder (-theta) % 360."""
    return (-int(theta)) % 360


def theta_of_folder(azimuth: int) -> int:
    return (-int(azimuth)) % 360


def build_room(plan: FloorPlan, sample_rate: int, max_order: int) -> pra.Room:
    walls = [pra.Material(float(plan.rooms[r].absorption), 0.0) for r in plan.polygon_rooms]
    room = pra.Room.from_corners(plan.polygon.T, fs=sample_rate, max_order=max_order, materials=walls)
    room.extrude(plan.wall_height, materials={"floor": pra.Material(float(plan.floor_absorption), 0.0),
                                              "ceiling": pra.Material(float(plan.ceiling_absorption), 0.0)})
    return room


def ear_positions(plan: FloorPlan, receivers: np.ndarray) -> np.ndarray:
    """(3, 4 * len(receivers)) microphone positions: receiver-major, then MIC_AZIMUTHS."""
    locs = []
    for n in receivers:
        x, y = plan.nodes[n]
        for az in MIC_AZIMUTHS:
            a = np.radians(az)
            locs.append((x + EAR_OFFSET * np.cos(a), y + EAR_OFFSET * np.sin(a), plan.ear_height))
    return np.asarray(locs, dtype=np.float64).T


def trim_tail(rir: np.ndarray, db: float = TAIL_DB) -> np.ndarray:
    """Cut a (T, 2) RIR where the energy still to come is below ``db`` relative to the total."""
    energy = np.sum(rir.astype(np.float64) ** 2, axis=1)
    total = energy.sum()
    if total <= 0:
        return np.zeros((1, 2), dtype=np.float32)
    remaining = np.cumsum(energy[::-1])[::-1]
    keep = int(np.nonzero(remaining >= total * 10 ** (db / 10.0))[0][-1]) + 1
    return np.ascontiguousarray(rir[:keep], dtype=np.float32)


def simulate_source(plan: FloorPlan, source: int, sample_rate: int, max_order: int,
                    receivers: np.ndarray | None = None) -> dict[tuple[int, int], np.ndarray]:
    """All binaural RIRs from ``source``: {(receiver, azimuth_folder): float32 (T, 2) (left, right)}."""
    if receivers is None:
        receivers = np.arange(len(plan.nodes))
    room = build_room(plan, sample_rate, max_order)
    sx, sy = plan.nodes[source]
    room.add_source([float(sx), float(sy), plan.ear_height])
    dirs = [Cardioid(DirectionVector(azimuth=float(az), colatitude=90.0, degrees=True))
            for _ in receivers for az in MIC_AZIMUTHS]
    room.add_microphone_array(ear_positions(plan, receivers), directivity=dirs)
    room.image_source_model()
    src = room.sources[0]
    vis = room.visibility[0]
    fdl = pra.constants.get("frac_delay_length")
    mono = []
    for m in range(room.mic_array.M):
        if not vis[m].any():   # no unobstructed path up to max_order: silence
            mono.append(np.zeros(1, dtype=np.float32))
            continue
        mono.append(np.asarray(compute_ism_rir(src, room.mic_array.R[:, m], room.mic_array.directivity[m],
                                               src.directions[m, :, :], vis[m, :], fdl, room.c, room.fs,
                                               room.octave_bands, min_phase=False, air_abs_coeffs=None),
                               dtype=np.float32))
    out: dict[tuple[int, int], np.ndarray] = {}
    for i, rcv in enumerate(receivers):
        for theta in THETAS:
            k = MIC_AZIMUTHS.index(theta)
            right = mono[4 * i + k]
            left = mono[4 * i + (k + 2) % 4]
            pair = np.zeros((max(len(left), len(right)), 2), dtype=np.float32)
            pair[:len(left), 0] = left
            pair[:len(right), 1] = right
            out[(int(rcv), azimuth_folder(theta))] = trim_tail(pair)
    return out
