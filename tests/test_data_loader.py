"""The loader reads a SoundSpaces-1.0 tree exactly as the original code does."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from saavn_common.data import SoundSpacesData, layout
from saavn_common.data.check import check_tree
from saavn_common.data.safe_pickle import safe_loads
from saavn_common.errors import DataError

from handmade_tree import write_tree


@pytest.mark.parametrize("dataset", ["replica", "mp3d"])
def test_coordinate_transform_round_trips_and_matches_soundspaces(dataset):
    mesh = np.array([[1.0, 2.0, 3.0], [-0.5, 0.25, 1.5]])
    sim = layout.mesh_to_sim(mesh, dataset)
    off = layout.Y_OFFSET[dataset]
    np.testing.assert_allclose(sim[0], [1.0, 3.0 - off, -2.0])
    np.testing.assert_allclose(layout.sim_to_mesh(sim, dataset), mesh)


def test_points_txt_agrees_with_graph_points(tmp_path):
    info = write_tree(tmp_path, "replica")
    data = SoundSpacesData(tmp_path, "replica")
    pts = data.points(info["scene"])
    scene = data.scene(info["scene"])
    for n, p in scene.positions.items():
        np.testing.assert_allclose(pts[n], p, atol=1e-9)


def test_position_matching_uses_two_decimal_key_and_misses_are_errors(tmp_path):
    info = write_tree(tmp_path)
    scene = SoundSpacesData(tmp_path, "mp3d").scene(info["scene"])
    p = info["sim"][5]
    assert scene.node_at(p + 0.001) == 5  # rounds to the same key
    assert layout.position_key(p) == "{:.2f}_{:.2f}_{:.2f}".format(*p)
    with pytest.raises(DataError, match="matches no graph node"):
        scene.node_at(p + np.array([0.3, 0, 0]))


def test_forward_rule_and_geodesics(tmp_path):
    info = write_tree(tmp_path, side=4)
    scene = SoundSpacesData(tmp_path, "mp3d").scene(info["scene"])
    # node 5 = (i=1, j=1): +x is node 9, +z is node 6
    assert scene.neighbor_in_direction(5, layout.orientation_of(270)) == 9  # θ=270 → orientation 0 (+x)
    assert scene.neighbor_in_direction(5, layout.orientation_of(180)) == 6  # θ=180 → orientation 90 (+z)
    assert scene.neighbor_in_direction(0, layout.orientation_of(0)) is None  # −z off the grid: collision
    assert scene.geodesic_steps(0, 15) == 6
    assert scene.geodesic_distance(0, 15) == pytest.approx(6.0)


def test_restricted_unpickler_refuses_code(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    with pytest.raises(DataError, match="refusing to unpickle"):
        safe_loads(pickle.dumps(Evil()))
    assert not marker.exists()
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):  # graphs pickled by any protocol load
        info = write_tree(tmp_path / f"p{protocol}")
        g = safe_loads(pickle.dumps(info["graph"], protocol=protocol))
        assert set(g.nodes) == set(info["graph"].nodes)


def test_malicious_graph_pkl_in_a_tree_is_refused_with_one_line(tmp_path):
    info = write_tree(tmp_path)
    gpath = layout.metadata_dir(tmp_path, "mp3d", info["scene"]) / "graph.pkl"
    gpath.write_bytes(pickle.dumps(subprocess.Popen))
    with pytest.raises(DataError, match="refusing to unpickle subprocess.Popen"):
        SoundSpacesData(tmp_path, "mp3d").scene(info["scene"])
    rep = check_tree(tmp_path, "mp3d")
    assert any("refusing to unpickle" in p for p in rep.problems)


def test_missing_and_empty_rirs_are_counted_silence(tmp_path):
    info = write_tree(tmp_path, skip_rirs=frozenset({(1, 2, 90)}))
    empty = layout.rir_path(tmp_path, "mp3d", info["scene"], 0, 3, 4)
    empty.write_bytes(b"")
    data = SoundSpacesData(tmp_path, "mp3d")
    scene = data.scene(info["scene"])
    ok = scene.rir(1, 2, 0)
    assert ok.shape == (64, 2) and ok.dtype == np.float32 and np.abs(ok).sum() > 0
    assert not np.any(scene.rir(1, 2, 90)) and data.rir_warnings == 1
    assert not np.any(scene.rir(3, 4, 0)) and data.rir_warnings == 2
    scene.rir(1, 2, 90)  # cached: not counted twice
    assert data.rir_warnings == 2


def test_missing_rirs_error_stops_with_the_file_named_instead_of_silence(tmp_path):
    info = write_tree(tmp_path, skip_rirs=frozenset({(1, 2, 90)}))
    data = SoundSpacesData(tmp_path, "mp3d", missing_rirs="error")
    scene = data.scene(info["scene"])
    assert np.abs(scene.rir(1, 2, 0)).sum() > 0  # present files play as before
    with pytest.raises(DataError, match=r"RIR .*/90/1_2\.wav is missing, empty or unreadable \(missing_rirs=error"):
        scene.rir(1, 2, 90)
    assert data.rir_warnings == 0
    with pytest.raises(DataError, match="must be silence or error"):
        SoundSpacesData(tmp_path, "mp3d", missing_rirs="ignore")


def test_sounds_episodes_and_observations(tmp_path):
    info = write_tree(tmp_path)
    data = SoundSpacesData(tmp_path, "mp3d")
    assert data.sounds.names == ["person6", "telephone"]
    w = data.sounds.waveform("telephone", 16000)
    assert w.shape == (16000,) and w.dtype == np.float32
    assert 0.45 < np.abs(w).max() < 0.55  # resampled 44.1 kHz → 16 kHz keeps the amplitude
    # int16 clips stay on the PCM scale by default (SoundSpaces' wavfile.read); amplitude='unit' scales to [-1, 1]
    assert 0.25 * 32767 < np.abs(data.sounds.waveform("person6", 16000)).max() < 0.35 * 32767
    assert 0.25 < np.abs(data.sounds.waveform("person6", 16000, amplitude="unit")).max() < 0.35
    assert 0.25 < np.abs(data.sounds.waveform("person6", 16000, "unit", "poly")).max() < 0.35
    eps = data.episodes("test_telephone")
    assert [e.start_theta for e in eps] == [0, 90]
    assert eps[0].scene == info["scene"] and eps[0].sound == "telephone"
    scene = data.scene(info["scene"])
    assert scene.node_at(eps[0].goal_position) == 15
    obs = scene.observation(3, 90)
    assert obs["rgb"][0, 0, 0] == 3 and obs["depth"][0, 0, 0] == pytest.approx(0.25)
    with pytest.raises(DataError, match="split 'nope' not found"):
        data.episodes("nope")


def test_check_passes_on_a_good_tree_and_names_each_problem(tmp_path):
    info = write_tree(tmp_path)
    rep = check_tree(tmp_path, "mp3d")
    assert rep.problems == [] and rep.summary["scenes"] == 1 and rep.summary["rir_files"] == 16 * 16 * 4
    (layout.sounds_dir(tmp_path) / "broken.wav").write_bytes(b"RIFFjunk")
    os.remove(layout.observations_path(tmp_path, "mp3d", info["scene"]))
    rep = check_tree(tmp_path, "mp3d")
    assert len(rep.problems) == 2
    assert any("broken.wav: unreadable wav" in p for p in rep.problems)
    assert any(p.endswith(f"{info['scene']}.pkl: missing") for p in rep.problems)


def test_cli_bad_input_is_one_line_and_nonzero(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.app.cli", "data", "check", "--data-root",
                        str(tmp_path / "nowhere"), "--dataset", "mp3d"], capture_output=True, text=True)
    assert r.returncode != 0
    assert r.stderr.strip().count("\n") == 0 and "data root not found" in r.stderr
    assert "Traceback" not in r.stderr
