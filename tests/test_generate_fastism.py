"""The numpy image-source model finds pyroomacoustics' paths, and the mp3d-like fast acoustics keep what agents need."""

from __future__ import annotations

import numpy as np
import pytest

from saavn_common.data.generate import acoustics, fastism
from saavn_common.data.generate.floorplan import generate_floorplan
from saavn_common.data.generate.presets import PRESETS, Y_OFFSET

from test_generate_acoustics import SR, _direct_energy, _ild_db, _node, _plan

FAST = {"sample_rate": SR, "late_seed": 0, "ism": "numpy", "rt_rays": 2000, "tail_db": -45.0, "max_rir_s": 0.375}


def _ears(plan, receivers):
    return (acoustics.ear_positions(plan, receivers),
            np.array([az for _ in receivers for az in acoustics.MIC_AZIMUTHS], np.float64))


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    n = max(len(a), len(b))
    x, y = np.zeros(n), np.zeros(n)
    x[:len(a)], y[:len(b)] = a, b
    return float(np.sum((x - y) ** 2) / max(np.sum(y ** 2), 1e-30))


@pytest.mark.parametrize("order", [1, 2])
def test_numpy_image_sources_equal_pyroomacoustics_in_a_multi_room_house(order):
    # a generated house: several rooms, doorways, thick interior walls, lattice-aligned ears (edge paths)
    p = PRESETS["mp3d-like"].with_(house_cells=((9, 9), (7, 7)), min_room_cells=3, max_room_cells=4)
    plan = generate_floorplan("t", p, np.random.default_rng([4, 0, 1]), Y_OFFSET["mp3d"])
    assert len(plan.rooms) >= 3
    rec = np.arange(len(plan.nodes))
    mics, facing = _ears(plan, rec)
    for src in (0, len(plan.nodes) // 2, len(plan.nodes) - 1):
        ref = acoustics._pra_ism(plan, src, SR, order, rec)
        got = fastism.ism_rirs(plan, src, mics, facing, acoustics.EAR_PATTERN_P, SR, order)
        assert len(got) == len(ref)
        heard = 0
        for a, b in zip(got, ref):
            assert len(a) == len(b)
            if np.any(b):
                heard += 1
                assert _rel_err(a, b) < 1e-5   # float32 rounding only
            else:
                assert not np.any(a)
        assert heard > len(rec)   # most ears hear something early


def test_numpy_image_sources_refuse_orders_above_two():
    plan = _plan([(0, 0, 4, 4)], [])
    mics, facing = _ears(plan, np.arange(2))
    with pytest.raises(ValueError, match="order <= 2"):
        fastism.ism_rirs(plan, 0, mics, facing, acoustics.EAR_PATTERN_P, SR, 3)


def _fast(plan, src, order=2):
    return acoustics.batch_from_params(plan, src, {**FAST, "ism_order": order})


def test_fast_acoustics_keep_the_goal_audibly_louder_than_its_neighbours():
    plan = _plan([(0, 0, 6, 6)], [])
    src = _node(plan, 2.5, 2.5)
    batch = _fast(plan, src)
    energy = lambda r: np.sum(r.astype(np.float64) ** 2, axis=0)  # noqa: E731  per ear
    for az in (0, 90, 180, 270):
        on_goal = energy(batch[(src, az)])
        for nb in (_node(plan, 2.5 + dx, 2.5 + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))):
            assert np.all(10 * np.log10(on_goal / energy(batch[(nb, az)])) > 6.0), (az, nb)


def test_fast_acoustics_occlude_the_direct_path_and_flip_the_ears():
    from saavn_common.data.generate.floorplan import door_cells

    plan = _plan([(0, 0, 5, 4), (5, 0, 10, 4)], [door_cells(1.0, "x", 5, 3, 1)])
    los = _fast(plan, _node(plan, 0.5, 1.5))[(_node(plan, 4.5, 1.5), 0)]
    occ = _fast(plan, _node(plan, 3.5, 1.5))[(_node(plan, 7.5, 1.5), 0)]
    assert _direct_energy(occ, 4.0) < 1e-3 * _direct_energy(los, 4.0)
    assert np.sum(occ.astype(np.float64) ** 2) > 0
    room = _plan([(0, 0, 6, 6)], [])
    rcv, src = _node(room, 2.5, 2.5), _node(room, 4.5, 2.5)   # source on the right at theta 0
    batch = _fast(room, src)
    assert _ild_db(batch[(rcv, 0)], 2.0) > 3.0 and _ild_db(batch[(rcv, 180)], 2.0) < -3.0
    np.testing.assert_array_equal(batch[(rcv, 0)][:, ::-1], batch[(rcv, 180)])


def test_fast_rirs_are_trimmed_and_capped_and_the_tail_keeps_its_energy():
    plan = _plan([(0, 0, 8, 6)], [])
    src, rcv = _node(plan, 1.5, 1.5), _node(plan, 6.5, 4.5)
    fast = _fast(plan, src)
    assert max(len(r) for r in fast.values()) <= int(0.375 * SR)
    full = acoustics.simulate_source(plan, src, SR, 2)   # v2: pyroomacoustics ISM, 2000 rays, -60 dB
    e = lambda r: float(np.sum(r.astype(np.float64) ** 2))  # noqa: E731
    # the same tail as v2 (2000 rays): total energy within 0.1 dB (what is trimmed lies below -45 dB)
    for az in (0, 90):
        assert abs(10 * np.log10(e(fast[(rcv, az)]) / e(full[(rcv, az)]))) < 0.1
