"""Loader ↔ generator round trip: what `saavn data make` writes, the SoundSpaces loader reads back unchanged."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from saavn_common.data import SoundSpacesData, layout
from saavn_common.data.check import check_tree
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import SPLITS, get_preset

SMALL = get_preset("tiny").with_(num_scenes=2)


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    full = tmp_path_factory.mktemp("full")
    lazy = tmp_path_factory.mktemp("lazy")
    make_dataset(SMALL, full, seed=5, progress=False, workers=1)
    make_dataset(SMALL, lazy, seed=5, rirs="lazy", progress=False, workers=1)
    return full, lazy


def test_generated_tree_passes_the_checker(trees):
    full, lazy = trees
    for root in (full, lazy):
        rep = check_tree(root, "mp3d")
        assert rep.problems == [], rep.problems
        assert rep.summary["scenes"] == 2 and rep.summary["sounds"] >= 101
    assert check_tree(full, "mp3d").summary["rir_files"] > 0


def test_loader_reads_episodes_graph_and_sensors_consistently(trees):
    full, _ = trees
    data = SoundSpacesData(full, "mp3d")
    assert data.sample_rate == 16000 and data.grid_size == 1.0
    assert set(SPLITS) <= set(data.splits())
    for name in data.scene_names:
        scene = data.scene(name)
        pts = data.points(name)
        for n, p in scene.positions.items():  # points.txt in the mesh frame ↔ graph 'point' in the sim frame
            np.testing.assert_allclose(pts[n], p, atol=1e-6)
    for split in ("train_telephone", "test_multiple_unheard"):
        eps = data.episodes(split)
        assert eps
        for ep in eps:
            scene = data.scene(ep.scene)
            s, g = scene.node_at(ep.start_position), scene.node_at(ep.goal_position)
            assert scene.geodesic_distance(s, g) == pytest.approx(ep.geodesic_distance)
            assert scene.geodesic_steps(s, g) > 4  # SoundSpaces' episode filters
            assert ep.geodesic_distance / scene.euclidean_distance(s, g) > 1.1 - 1e-9
            assert ep.sound in data.sounds.names
        if split.endswith("unheard"):
            assert {e.sound for e in eps} <= set(data.sounds.unheard)
    scene = data.scene(data.scene_names[0])
    n0, n1 = (int(x) for x in scene.nodes[:2])
    rir = scene.rir(n0, n1, 90)
    assert rir.dtype == np.float32 and rir.ndim == 2 and rir.shape[1] == 2 and np.abs(rir).max() > 0
    obs = scene.observation(n0, 270)
    assert obs["rgb"].shape == (64, 64, 3) and obs["depth"].shape == (64, 64, 1)
    assert data.rir_warnings == 0
    assert "person6" in data.sounds.person


def test_lazy_tree_synthesises_missing_rirs_equal_to_the_full_tree(trees):
    full, lazy = trees
    f, z = SoundSpacesData(full, "mp3d"), SoundSpacesData(lazy, "mp3d")
    assert z.lazy_rirs and not f.lazy_rirs
    name = f.scene_names[-1]
    nodes = [int(x) for x in f.scene(name).nodes]
    r, s = nodes[0], nodes[-1]
    path = layout.rir_path(lazy, "mp3d", name, 180, r, s)
    assert not path.exists()
    np.testing.assert_allclose(z.scene(name).rir(r, s, 180), f.scene(name).rir(r, s, 180), atol=1e-6)
    assert path.exists() and z.rir_warnings == 0  # cached into the same layout


def test_data_check_cli_prints_summary_and_exits_zero(trees):
    full, _ = trees
    r = subprocess.run([sys.executable, "-m", "services.app.cli", "data", "check", "--data-root", str(full),
                        "--dataset", "mp3d"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "result: OK" in r.stdout and "scenes: 2" in r.stdout
