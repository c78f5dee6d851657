"""Physics of the generated binaural RIRs: walls occlude the direct path, and turning 180 degrees swaps the ears."""

from __future__ import annotations

import numpy as np
import pyroomacoustics as pra
import pytest

from saavn_common.data.generate import acoustics
from saavn_common.data.generate.floorplan import FloorPlan, Room, door_cells, finish_plan

SR = 16000


def _plan(rects, doors, grid=1.0) -> FloorPlan:
    rooms = [Room(rect=r, absorption=0.3, wall_rgb=(0.8, 0.8, 0.8), floor_rgb=(0.4, 0.3, 0.2), texture=0,
                  texture_freq=1.0) for r in rects]
    nx_ = max(r[2] for r in rects)
    ny_ = max(r[3] for r in rects)
    plan = FloorPlan(name="t", grid=grid, nx=nx_, ny=ny_, wall_height=2.6, ear_height=1.5, rooms=rooms,
                     doors=doors, floor_absorption=0.2, ceiling_absorption=0.3)
    assert finish_plan(plan, min_component=1)
    return plan


def _node(plan: FloorPlan, x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(plan.nodes - np.array([x, y]), axis=1)))


def _direct_energy(rir: np.ndarray, dist: float) -> float:
    # pyroomacoustics delays every arrival by half its fractional-delay filter
    n0 = int(round(dist / pra.constants.get("c") * SR)) + pra.constants.get("frac_delay_length") // 2
    return float(np.sum(rir[max(0, n0 - 8):n0 + 9].astype(np.float64) ** 2))


def test_wall_between_source_and_receiver_removes_the_direct_path():
    # two 5 x 4 m rooms sharing the wall x = 5, joined by a door in the top lattice row only
    plan = _plan([(0, 0, 5, 4), (5, 0, 10, 4)], [door_cells(1.0, "x", 5, 3, 1)])
    los_src, los_rcv = _node(plan, 0.5, 1.5), _node(plan, 4.5, 1.5)      # 4 m apart, same room
    occ_src, occ_rcv = _node(plan, 3.5, 1.5), _node(plan, 7.5, 1.5)      # 4 m apart, wall in between
    assert plan.segment_free(plan.nodes[los_src], plan.nodes[los_rcv])
    assert not plan.segment_free(plan.nodes[occ_src], plan.nodes[occ_rcv])
    los = acoustics.simulate_source(plan, los_src, SR, 3)[(los_rcv, 0)]
    occ = acoustics.simulate_source(plan, occ_src, SR, 3)[(occ_rcv, 0)]
    e_los, e_occ = _direct_energy(los, 4.0), _direct_energy(occ, 4.0)
    assert e_los > 0
    assert e_occ < 1e-3 * e_los, (e_los, e_occ)
    # the occluded source is still heard, through reflections via the doorway
    assert np.sum(occ.astype(np.float64) ** 2) > 0


def _ild_db(rir: np.ndarray, dist: float) -> float:
    # direct sound + early reflections (up to 5 ms after the direct arrival) carry the direction; the
    # ray-traced diffuse tail is, by design, the same level in both ears
    n0 = int(round(dist / pra.constants.get("c") * SR)) + pra.constants.get("frac_delay_length") // 2
    e = np.sum(rir[: n0 + int(0.005 * SR)].astype(np.float64) ** 2, axis=0)
    assert e.min() > 0
    return float(10 * np.log10(e[1] / e[0]))   # right over left


@pytest.mark.parametrize("theta", [0, 90])
def test_left_right_level_difference_flips_when_the_agent_turns_around(theta):
    plan = _plan([(0, 0, 6, 6)], [])
    rcv = _node(plan, 2.5, 2.5)
    # a source on the agent's right at heading theta: plan azimuth of the right ear is theta
    a = np.radians(theta)
    src = _node(plan, 2.5 + 2 * np.cos(a), 2.5 + 2 * np.sin(a))
    batch = acoustics.simulate_source(plan, src, SR, 2)
    facing = batch[(rcv, acoustics.azimuth_folder(theta))]
    turned = batch[(rcv, acoustics.azimuth_folder(theta + 180))]
    assert _ild_db(facing, 2.0) > 3.0
    assert _ild_db(turned, 2.0) < -3.0
    # the ears swap exactly: same microphones, opposite channels
    np.testing.assert_array_equal(facing[:, ::-1], turned)


def test_rir_tail_is_trimmed_at_minus_60_db():
    rir = np.zeros((1000, 2), dtype=np.float32)
    rir[10] = 1.0
    rir[500] = 1e-4    # -80 dB: below the threshold, dropped
    out = acoustics.trim_tail(rir)
    assert out.shape == (11, 2) and out.dtype == np.float32
    assert acoustics.trim_tail(np.zeros((50, 2), np.float32)).shape == (1, 2)


def test_standing_on_the_source_is_louder_than_one_step_away():
    # v1's full-cardioid ears put the head centre in both ears' rear null: on the goal the direct sound vanished
    plan = _plan([(0, 0, 6, 6)], [])
    src = _node(plan, 2.5, 2.5)
    batch = acoustics.simulate_source(plan, src, SR, 2)
    energy = lambda r: np.sum(r.astype(np.float64) ** 2, axis=0)  # noqa: E731  per ear
    for az in (0, 90, 180, 270):
        on_goal = energy(batch[(src, az)])
        for nb in (_node(plan, 2.5 + dx, 2.5 + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))):
            assert np.all(10 * np.log10(on_goal / energy(batch[(nb, az)])) > 6.0), (az, nb)


def test_diffuse_tail_has_the_energy_of_pyroomacoustics_hybrid_model():
    # Our dense-noise tail must carry the ray tracer's energy as pyroomacoustics' own hybrid RIR does (v1 carried
    # hbss times more: +18 dB at 16 kHz). Reference: omni microphone, pyroomacoustics' compute_rir with ray
    # tracing, minus its image-source part (uncorrelated, so energies add).
    plan = _plan([(0, 0, 6, 5)], [])
    src, rcv, order = _node(plan, 1.5, 1.5), _node(plan, 4.5, 3.5), 2
    ours = acoustics.late_tails(plan, src, np.array([rcv]), SR, order, seed=0)
    e_ours = np.mean([np.sum(t.astype(np.float64) ** 2) for t in ours]) / acoustics.CARDIOID_DIFFUSE_GAIN ** 2

    def pra_rir(rt: bool) -> np.ndarray:
        room = acoustics.build_room(plan, SR, order, ray_tracing=rt)
        if rt:
            room.set_ray_tracing(n_rays=acoustics.RT_RAYS, receiver_radius=0.5, energy_thres=1e-7, time_thres=2.0,
                                 hist_bin_size=0.004)
        room.add_source([*map(float, plan.nodes[src]), plan.ear_height])
        room.add_microphone_array(np.array([[*map(float, plan.nodes[rcv]), plan.ear_height]]).T)
        pra.random.seed(numpy=[0, src], libroom=src)
        room.compute_rir()
        return np.asarray(room.rir[0][0], np.float64)

    e_ref = np.sum(pra_rir(True) ** 2) - np.sum(pra_rir(False) ** 2)
    assert e_ref > 0
    assert abs(10 * np.log10(e_ours / e_ref)) < 3.0, (e_ours, e_ref)
