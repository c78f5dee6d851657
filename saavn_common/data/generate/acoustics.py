"""Binaural RIRs from pyroomacoustics' image-source method in the house's non-convex (multi-room) geometry.

Early part: image sources (exact, directional); late part: pyroomacoustics' ray tracer in hybrid mode (diffuse
tail, so sources deep in other rooms are still heard). One simulation per source node computes every receiver at once: each node carries four ear microphones at
0.09 m from the head centre along +x, +y, -x, -y (plan frame), each a cardioid facing outwards. For agent angle
theta the right ear points along plan azimuth theta and the left ear along theta + 180, so an agent that turns 180
degrees swaps its ears exactly. pyroomacoustics checks every image source for obstruction by the walls, so an
occluded source is heard only through reflection paths that pass the doorways.
"""

from __future__ import annotations

import time

import numpy as np
import pyroomacoustics as pra
from pyroomacoustics.directivities import CardioidFamily, DirectionVector
from pyroomacoustics.simulation.ism import compute_ism_rir
from pyroomacoustics.simulation.rt import adjust_length_and_stack, interp_hist

from . import fastism
from .floorplan import FloorPlan

MODEL_VERSION = 2        # bump when the RIRs of a given (plan, seed) change; trees of another version are refused
# v1 (before 2026-12-15): diffuse tail hbss× too energetic (see late_tails), full-cardioid ears (goal in the null).
# v2: tail energy as pyroomacoustics' hybrid model, sub-cardioid ears.
# pyroomacoustics' simulation is part of the model too: 0.11.0 changed every RIR of a tree (on tiny: energies 7-11 %
# lower, centroids 10-16 samples later; a shipped checkpoint's SR moved by 3.5 points on the held-out test houses),
# so pyproject pins the release the published data was made with, every tree records its own, and RIRs added to a
# tree (lazy synthesis, a resumed `saavn data make`) must come from that same release
EAR_OFFSET = 0.09        # m, head centre to each ear
TAIL_DB = -60.0          # trim the RIR where the remaining (backward-integrated) energy falls below this
MIC_AZIMUTHS = (0, 90, 180, 270)   # plan-frame facing of the four ear microphones of a node
THETAS = (0, 90, 180, 270)
RT_RAYS = 2000           # ray-tracing rays for the late diffuse tail (beyond the image-source order)
# Ear pattern p + (1 - p)·cos(angle): a sub-cardioid (rear gain 2p - 1 = 0.5, ILD up to 9.5 dB). v1 used a full
# cardioid (p = 0.5), whose rear null sits exactly on the head centre: standing on the goal, both ears faced away
# from the source and the direct sound vanished, so the goal was quieter than its neighbours.
EAR_PATTERN_P = 0.75
# random-incidence energy response of that pattern relative to an omni (p² + (1 - p)²/3); scales the diffuse tail
CARDIOID_DIFFUSE_GAIN = float(np.sqrt(EAR_PATTERN_P ** 2 + (1.0 - EAR_PATTERN_P) ** 2 / 3.0))

pra.constants.set("num_threads", 1)   # we parallelise over sources ourselves


def simulator_mismatch(manifest: dict | None) -> str | None:
    """Why RIRs synthesised here would not belong to the tree of ``manifest``: it was made with another
    pyroomacoustics (None: the same one, or a tree that does not say)."""
    made = ((manifest or {}).get("versions") or {}).get("pyroomacoustics")
    if made is None or made == pra.__version__:
        return None
    return (f"its RIRs were made with pyroomacoustics {made} but {pra.__version__} is installed, whose RIRs differ "
            f"(docs/data.md); install pyroomacoustics=={made} or regenerate the tree")


def azimuth_folder(theta: int) -> int:
    """SoundSpaces stores the RIR for agent angle theta under folder (-theta) % 360."""
    return (-int(theta)) % 360


def theta_of_folder(azimuth: int) -> int:
    return (-int(azimuth)) % 360


def build_room(plan: FloorPlan, sample_rate: int, max_order: int, ray_tracing: bool = False) -> pra.Room:
    walls = [pra.Material(float(plan.rooms[r].absorption), 0.0) for r in plan.polygon_rooms]
    room = pra.Room.from_corners(plan.polygon.T, fs=sample_rate, max_order=max_order, materials=walls,
                                 ray_tracing=ray_tracing)
    room.extrude(plan.wall_height, materials={"floor": pra.Material(float(plan.floor_absorption), 0.0),
                                              "ceiling": pra.Material(float(plan.ceiling_absorption), 0.0)})
    return room


_RT_ROOMS: dict[tuple, pra.Room] = {}   # fast path: one ray-tracing room per (plan, rate, order) and process


def _rt_room(plan: FloorPlan, sample_rate: int, max_order: int, receivers: np.ndarray, reuse: bool) -> pra.Room:
    """The ray-tracing room with one omni receiver per node; ``reuse`` keeps it for the plan's next source
    (building it, mostly pyroomacoustics' non-convex wall search, costs ~0.3 s on an mp3d-like house)."""
    key = (plan.name, id(plan), sample_rate, max_order, tuple(int(r) for r in receivers))
    room = _RT_ROOMS.get(key) if reuse else None
    if room is None:
        room = build_room(plan, sample_rate, max_order, ray_tracing=True)
        room.set_ray_tracing(n_rays=RT_RAYS, receiver_radius=min(0.5, plan.grid / 2), energy_thres=1e-7,
                             time_thres=2.0, hist_bin_size=0.004)
        centres = np.array([[plan.nodes[n][0], plan.nodes[n][1], plan.ear_height] for n in receivers]).T
        room.add_microphone_array(centres)
        if reuse:
            _RT_ROOMS.clear()   # one plan at a time: a synthesis worker moves through scenes
            _RT_ROOMS[key] = room
    room.sources = []
    return room


def late_tails(plan: FloorPlan, source: int, receivers: np.ndarray, sample_rate: int, max_order: int,
               seed: int, rt_rays: int = RT_RAYS, reuse_room: bool = False) -> list[np.ndarray]:
    """Diffuse late reverberation per ear microphone (receiver-major, MIC_AZIMUTHS), from pyroomacoustics' ray
    tracer in hybrid mode (it only records energy beyond the image-source order, so nothing is counted twice).

    pyroomacoustics has no directional receivers for ray tracing, so one omni sphere per node collects the energy
    histogram and each ear gets its own noise realisation (a diffuse field decorrelates across the head)."""
    room = _rt_room(plan, sample_rate, max_order, receivers, reuse_room)
    room.rt_args["n_rays"] = int(rt_rays)
    sx, sy = plan.nodes[source]
    room.add_source([float(sx), float(sy), plan.ear_height])
    # the ray tracer is random (libroom RNG) and so is the tail noise: seed both per source so lazy synthesis
    # reproduces full mode bit for bit
    pra.random.seed(numpy=[seed, source], libroom=int(seed) * 1_000_003 + int(source))
    room.ray_tracing()
    rng = np.random.default_rng([seed, source, 7])
    fdl2 = pra.constants.get("frac_delay_length") // 2
    hbss = int(room.rt_args["hist_bin_size_samples"])
    tails = []
    for i in range(len(receivers)):
        hists = room.rt_histograms[i][0]
        n_bins = max((int(np.nonzero(h.sum(axis=0))[0][-1]) + 1 if h.any() else 0) for h in hists)
        if n_bins < 2:
            tails += [np.zeros(1, np.float32)] * len(MIC_AZIMUTHS)
            continue
        # The histogram holds energy per bin of hbss samples. pyroomacoustics' compute_rt_rir scales its carrier to
        # unit energy *per bin* before multiplying by sqrt(hist); we use a dense Gaussian carrier (instead of its
        # pure-Python sparse Poisson train) with the same per-bin energy, i.e. power 1/hbss per sample. (A
        # unit-power-per-sample carrier made the tail hbss× too energetic: +18 dB at 16 kHz, +22 dB at 44.1 kHz,
        # drowning the direct path even at the source, so the goal sounded like its neighbours.)
        env = np.sqrt(np.maximum(interp_hist(adjust_length_and_stack(hists, n_bins).sum(axis=(0, 1)),
                                             n_bins * hbss), 0.0) / hbss) * CARDIOID_DIFFUSE_GAIN
        for _ in MIC_AZIMUTHS:
            noise = rng.standard_normal(len(env))
            tails.append(np.pad(noise * env, (fdl2, 0)).astype(np.float32))
    return tails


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
                    receivers: np.ndarray | None = None, late_seed: int | None = 0, ism: str = "pra",
                    rt_rays: int = RT_RAYS, tail_db: float = TAIL_DB,
                    timings: dict | None = None) -> dict[tuple[int, int], np.ndarray]:
    """All binaural RIRs from ``source``: {(receiver, azimuth_folder): float32 (T, 2) (left, right)}.

    Early part: image sources up to ``max_order`` with cardioid ears; late part: ray-traced diffuse tail
    (``late_seed=None`` leaves it out). ``ism="numpy"`` finds the same image sources with
    :mod:`fastism` (order <= 2) and keeps the scene's ray-tracing room between sources; ``rt_rays`` and ``tail_db``
    are the ray count and trim level (see the presets: tiny keeps the defaults, so its RIRs are unchanged).
    ``timings`` (a dict) receives the seconds of each stage."""
    clock = time.perf_counter()
    if receivers is None:
        receivers = np.arange(len(plan.nodes))
    if ism == "numpy":
        mono = fastism.ism_rirs(plan, source, ear_positions(plan, receivers),
                                np.array([az for _ in receivers for az in MIC_AZIMUTHS], np.float64),
                                EAR_PATTERN_P, sample_rate, max_order)
    elif ism == "pra":
        mono = _pra_ism(plan, source, sample_rate, max_order, receivers)
    else:
        raise ValueError(f"unknown image-source implementation {ism!r} (pra or numpy)")
    clock = _lap(timings, "image sources", clock)
    if late_seed is not None:
        tails = late_tails(plan, source, receivers, sample_rate, max_order, late_seed, rt_rays=rt_rays,
                           reuse_room=ism == "numpy")
        for m, tail in enumerate(tails):
            if len(tail) > len(mono[m]):
                mono[m] = np.concatenate([mono[m], np.zeros(len(tail) - len(mono[m]), np.float32)])
            mono[m][:len(tail)] += tail
    clock = _lap(timings, "ray tracing + tail", clock)
    out: dict[tuple[int, int], np.ndarray] = {}
    # heading theta + 180 hears the same two microphones with the channels swapped (and trims identically: the
    # per-sample energy is the same sum), so the numpy path assembles and trims two headings and mirrors them
    mirror = ism == "numpy"
    for i, rcv in enumerate(receivers):
        for theta in (THETAS[:2] if mirror else THETAS):
            k = MIC_AZIMUTHS.index(theta)
            right = mono[4 * i + k]
            left = mono[4 * i + (k + 2) % 4]
            pair = np.zeros((max(len(left), len(right)), 2), dtype=np.float32)
            pair[:len(left), 0] = left
            pair[:len(right), 1] = right
            out[(int(rcv), azimuth_folder(theta))] = trimmed = trim_tail(pair, tail_db)
            if mirror:
                out[(int(rcv), azimuth_folder(theta + 180))] = np.ascontiguousarray(trimmed[:, ::-1])
    _lap(timings, "assemble + trim", clock)
    return out


def _lap(timings: dict | None, name: str, since: float) -> float:
    now = time.perf_counter()
    if timings is not None:
        timings[name] = timings.get(name, 0.0) + now - since
    return now


def cap_length(rir: np.ndarray, max_len: int, fade: int) -> np.ndarray:
    """Cut a (T, 2) RIR to ``max_len`` samples, the last ``fade`` of them faded out by a raised cosine."""
    if max_len <= 0 or len(rir) <= max_len:
        return rir
    out = np.array(rir[:max_len], dtype=np.float32)
    f = min(fade, max_len)
    out[max_len - f:] *= (0.5 + 0.5 * np.cos(np.pi * (np.arange(f) + 1) / f)).astype(np.float32)[:, None]
    return out


def batch_from_params(plan: FloorPlan, source: int, params: dict,
                      timings: dict | None = None) -> dict[tuple[int, int], np.ndarray]:
    """One source's batch with the acoustic parameters a scene records (``saavn_floorplan.json["acoustics"]``);
    keys missing from older trees mean the v2 defaults (pyroomacoustics ISM, 2000 rays, -60 dB, no cap)."""
    sr = int(params["sample_rate"])
    batch = simulate_source(plan, int(source), sr, int(params["ism_order"]), late_seed=params["late_seed"],
                            ism=params.get("ism", "pra"), rt_rays=int(params.get("rt_rays", RT_RAYS)),
                            tail_db=float(params.get("tail_db", TAIL_DB)), timings=timings)
    cap = int(round(float(params.get("max_rir_s", 0.0)) * sr))
    if cap > 0:
        clock = time.perf_counter()
        fade = int(0.01 * sr)
        batch = {k: cap_length(v, cap, fade) for k, v in batch.items()}
        _lap(timings, "assemble + trim", clock)
    return batch


def _pra_ism(plan: FloorPlan, source: int, sample_rate: int, max_order: int, receivers: np.ndarray) -> list[np.ndarray]:
    """Early RIR per ear microphone (receiver-major, MIC_AZIMUTHS) from pyroomacoustics' non-convex ISM."""
    room = build_room(plan, sample_rate, max_order)
    sx, sy = plan.nodes[source]
    room.add_source([float(sx), float(sy), plan.ear_height])
    dirs = [CardioidFamily(DirectionVector(azimuth=float(az), colatitude=90.0, degrees=True), p=EAR_PATTERN_P)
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
    return mono
