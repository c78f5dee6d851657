"""A worker on a fresh lazy tree never waits for room acoustics inside a step.

Stated bound: after the first reset (which may synthesise one goal in-process), no step synthesises anything
in-process and no step takes longer than STEP_BOUND_S, although one source batch of this house takes longer than
that to simulate; the background pool fills the tree meanwhile and the envs move onto what it wrote.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate import acoustics
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.writer import load_floorplan
from saavn_common.env.config import AttackerConfig, EnvConfig
from saavn_common.env.sim import EnvSource
from saavn_common.env.vector import VectorEnv

from fast_preset import FAST_SMALL

STEP_BOUND_S = 0.5
# one ~190-node house: a source batch takes ~0.7-2 s here, far above a step (~2-10 ms)
HOUSE = FAST_SMALL.with_(num_scenes=1, house_cells=((16, 16), (12, 12)), min_room_cells=3, max_room_cells=6)


@pytest.fixture(scope="module")
def lazy_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("lazy") / "t"
    make_dataset(HOUSE, out, seed=1, rirs="lazy", progress=False, workers=1)
    return out


@pytest.mark.slow
def test_steps_never_wait_for_synthesis_on_a_fresh_lazy_tree(lazy_root):
    data = SoundSpacesData(lazy_root, "mp3d")
    scene = data.scene_names[0]
    plan, meta = load_floorplan(lazy_root, "mp3d", scene)
    t = time.perf_counter()
    acoustics.batch_from_params(plan, 0, meta["acoustics"])
    one_batch_s = time.perf_counter() - t
    cfg = EnvConfig(num_attackers=1, attacker=AttackerConfig(pos="random", vol="random", cat="random"))
    try:
        source = EnvSource.from_data(data, "train_telephone")
        assert source.ready is not None
        env = VectorEnv(source, None, num_envs=4, cfg=cfg, seed=0)
        env.reset()
        after_reset = data._synthesizer().computed_sources
        assert after_reset <= 1   # at most the first goal, in-process
        rng = np.random.default_rng(0)
        times, held = [], 0
        deadline = time.monotonic() + 12.0
        while time.monotonic() < deadline:
            before = [s.attackers[0].node for s in env.sims]
            t = time.perf_counter()
            _, _, done, info = env.step(rng.integers(1, 4, size=4))
            times.append(time.perf_counter() - t)
            for k, s in enumerate(env.sims):
                if not done[k] and info["attacker_applied"][k][0][0] == 1 and s.attackers[0].node == before[k] \
                        and s.scene.neighbor_in_direction(before[k], (270 - s.attackers[0].theta) % 360) is not None:
                    held += 1
        synth = data._synthesizer()
        on_disk = sum(synth.batch_done(scene, k) for k in range(synth.num_nodes(scene)))
    finally:
        data.close_rir_pool()
    assert synth.computed_sources == after_reset, "a step synthesised RIRs in-process"
    assert one_batch_s > STEP_BOUND_S, f"house too small to show anything ({one_batch_s:.2f} s a batch)"
    assert max(times) < STEP_BOUND_S, (max(times), sorted(times)[-5:])
    assert held > 0              # missing RIRs were met and not waited for ...
    assert on_disk > after_reset  # ... while the pool wrote batches (the in-process one aside)
    assert len(times) > 200


def test_a_complete_tree_gets_no_pool_and_no_readiness_checks(tmp_path):
    out = tmp_path / "full"
    make_dataset(FAST_SMALL.with_(num_scenes=1), out, seed=1, rirs="full", progress=False, workers=1)
    data = SoundSpacesData(out, "mp3d")
    source = EnvSource.from_data(data, "train_telephone")
    assert source.ready is None and data._pool is None


def test_a_lazy_tiny_tree_keeps_exact_synchronous_synthesis(tmp_path, monkeypatch):
    from saavn_common.data.generate.presets import get_preset

    out = tmp_path / "tiny"
    make_dataset(get_preset("tiny").with_(num_scenes=1, house_cells=((4, 4), (4, 4))), out, seed=1, rirs="lazy",
                 progress=False, workers=1)
    monkeypatch.delenv("SAAVN_RIR_BACKGROUND", raising=False)
    data = SoundSpacesData(out, "mp3d")
    assert data.lazy_rirs and not data.background_rirs
    source = EnvSource.from_data(data, "train_telephone")
    assert source.ready is None and data._pool is None
    monkeypatch.setenv("SAAVN_RIR_BACKGROUND", "1")   # opt in
    assert SoundSpacesData(out, "mp3d").background_rirs
