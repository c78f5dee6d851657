"""The procedural generator writes a complete, deterministic, resumable SoundSpaces 1.0 tree (full and lazy RIRs)."""

from __future__ import annotations

import gzip
import json
import math
import multiprocessing as mp
import pickle
import shutil
from pathlib import Path

import networkx as nx
import numpy as np
import pyroomacoustics as pra
import pytest
from scipy.io import wavfile

from saavn_common.data.generate import soundbank
from saavn_common.data.generate.episodes import MIN_RATIO, MIN_STEPS
from saavn_common.data.generate.floorplan import FloorPlan, Room, finish_plan
from saavn_common.data.generate.lazy import LazyRirSynthesizer
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.shards import fill_shard
from saavn_common.data.generate.presets import SPLITS, get_preset
from saavn_common.data.generate.writer import load_floorplan, read_rir, rir_path
from saavn_common.data.loader import SoundSpacesData
from saavn_common.errors import DataError, UserError

# the tiny preset's code path with two 4 x 4 m houses (16 nodes each): a few seconds on one core
SMALL = get_preset("tiny").with_(num_scenes=2, house_cells=((4, 4), (4, 4)))
DS = "mp3d"


@pytest.fixture(scope="module")
def full_tree(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("full")
    return out, make_dataset(SMALL, out, seed=3, progress=False, workers=1)


@pytest.fixture(scope="module")
def lazy_tree(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("lazy")
    return out, make_dataset(SMALL, out, seed=3, rirs="lazy", progress=False, workers=1)


def _load_graph(root: Path, scene: str) -> nx.Graph:
    return pickle.loads((root / "metadata" / DS / scene / "graph.pkl").read_bytes())


def _episodes(root: Path, split: str, scene: str) -> list[dict]:
    return json.loads(gzip.decompress((root / "datasets" / DS / "v1" / split / "content" / f"{scene}.json.gz").read_bytes()))["episodes"]


def test_tree_has_every_soundspaces_file_with_the_right_shapes(full_tree):
    root, man = full_tree
    scenes = man["datasets"][DS]["scenes"]
    assert man["status"] == "complete" and man["complete_scenes"] == scenes and len(scenes) == 2
    sounds = sorted(p.stem for p in (root / "sounds" / "1s_all").glob("*.wav"))
    assert len(sounds) >= 101 and "telephone" in sounds and {f"person{i}" for i in range(1, 9)} <= set(sounds)
    sr, clip = wavfile.read(root / "sounds" / "1s_all" / "person6.wav")
    assert sr == 44100 and clip.shape == (44100,)
    for split in SPLITS:
        top = json.loads(gzip.decompress((root / "datasets" / DS / "v1" / split / f"{split}.json.gz").read_bytes()))
        assert top == {"episodes": []}
    for scene in scenes:
        graph = _load_graph(root, scene)
        n = graph.number_of_nodes()
        assert n >= 16 and sorted(graph.nodes) == list(range(n))
        rows = [line.split("\t") for line in (root / "metadata" / DS / scene / "points.txt").read_text().splitlines()]
        assert len(rows) == n
        for idx, x, y, z in rows:
            sim = (float(x), float(z) - 1.5, -float(y))     # SoundSpaces' mp3d transform
            point = graph.nodes[int(idx)]["point"]
            assert all(type(c) is float for c in point)
            assert "{:.2f}_{:.2f}_{:.2f}".format(*sim) == "{:.2f}_{:.2f}_{:.2f}".format(*point)
        obs = pickle.loads((root / "scene_observations" / DS / f"{scene}.pkl").read_bytes())
        assert set(obs) == {(i, t) for i in range(n) for t in (0, 90, 180, 270)}
        o = obs[(0, 0)]
        assert o["rgb"].dtype == np.uint8 and o["rgb"].shape == (64, 64, 3)
        assert o["depth"].dtype == np.float32 and o["depth"].shape == (64, 64, 1)
        assert 0.0 <= o["depth"].min() and o["depth"].max() <= 1.0 and o["depth"].std() > 0
        for az in (0, 90, 180, 270):
            files = list((root / "binaural_rirs" / DS / scene / str(az)).glob("*.wav"))
            assert len(files) == n * n
        sr, rir = wavfile.read(rir_path(root, DS, scene, 90, 1, 0))
        assert sr == 16000 and rir.dtype == np.float32 and rir.ndim == 2 and rir.shape[1] == 2


def test_graph_edges_never_cross_walls_and_small_components_are_gone(full_tree):
    root, man = full_tree
    for scene in man["datasets"][DS]["scenes"]:
        plan, _ = load_floorplan(root, DS, scene)
        graph = _load_graph(root, scene)
        for a, b in graph.edges:
            assert math.isclose(np.linalg.norm(plan.nodes[a] - plan.nodes[b]), plan.grid)
            assert plan.segment_free(plan.nodes[a], plan.nodes[b])
        assert all(len(c) >= SMALL.min_component for c in nx.connected_components(graph))


def test_small_components_are_removed_from_the_graph():
    def room(rect):
        return Room(rect=rect, absorption=0.2, wall_rgb=(1, 1, 1), floor_rgb=(0, 0, 0), texture=0, texture_freq=1)
    # a 4 x 3 room and a sealed 1 x 1 closet: the closet's single node is an isolated component
    plan = FloorPlan(name="c", grid=1.0, nx=5, ny=3, wall_height=2.5, ear_height=1.5,
                     rooms=[room((0, 0, 4, 3)), room((4, 0, 5, 1))], doors=[], floor_absorption=0.1,
                     ceiling_absorption=0.1)
    # a sealed closet makes two polygons, which the generator rejects; the graph step is what we check here
    assert not finish_plan(plan, min_component=2)
    from saavn_common.data.generate.floorplan import _build_graph
    _build_graph(plan, min_component=2)
    assert len(plan.nodes) == 12 and not any((plan.nodes == [4.5, 0.5]).all(axis=1))


def test_episodes_follow_the_soundspaces_filters_and_sound_splits(full_tree):
    root, man = full_tree
    unheard = set(man["sounds"]["unheard"])
    assert unheard and "telephone" not in unheard and not any(s.startswith("person") for s in unheard)
    for scene in man["datasets"][DS]["scenes"]:
        graph = _load_graph(root, scene)
        key = {"{:.2f}_{:.2f}_{:.2f}".format(*graph.nodes[n]["point"]): n for n in graph.nodes}
        pairs = {}
        for split in SPLITS:
            eps = _episodes(root, split, scene)
            assert len(eps) == SMALL.episodes[split]
            for e in eps:
                a = key["{:.2f}_{:.2f}_{:.2f}".format(*e["start_position"])]
                b = key["{:.2f}_{:.2f}_{:.2f}".format(*e["goals"][0]["position"])]
                steps = nx.shortest_path_length(graph, a, b)
                euclid = np.linalg.norm(np.subtract(e["start_position"], e["goals"][0]["position"]))
                assert steps > MIN_STEPS and steps * 1.0 / euclid > MIN_RATIO
                assert e["info"]["geodesic_distance"] == steps * 1.0 and e["info"]["num_action"] > steps
                assert e["scene_id"] == f"{scene}/{scene}.glb"
                qx, qy, qz, qw = e["start_rotation"]
                theta = round(math.degrees(2 * math.atan2(qy, qw))) % 360
                assert qx == qz == 0 and theta in (0, 90, 180, 270)
                sound = e["info"]["sound"]
                if split.endswith("telephone"):
                    assert sound == "telephone"
                elif split == "test_multiple_unheard":
                    assert sound in unheard
                else:
                    assert sound not in unheard
                pairs.setdefault(split.split("_")[0], set()).add((a, b))
        # tiny reuses its scenes, so val/test use start/goal pairs never seen in training
        assert not (pairs["train"] & pairs["val"]) and not (pairs["train"] & pairs["test"])


def test_same_seed_gives_the_same_bytes(full_tree, tmp_path):
    root, man = full_tree
    again = tmp_path / "again"
    make_dataset(SMALL.with_(num_scenes=1), again, seed=3, progress=False, workers=2)
    scene = man["datasets"][DS]["scenes"][0]
    sample = [f"metadata/{DS}/{scene}/points.txt", f"metadata/{DS}/{scene}/graph.pkl",
              f"scene_observations/{DS}/{scene}.pkl", "sounds/1s_all/telephone.wav", "sounds/1s_all/music_3.wav",
              f"datasets/{DS}/v1/train_multiple/content/{scene}.json.gz",
              f"binaural_rirs/{DS}/{scene}/0/3_0.wav", f"binaural_rirs/{DS}/{scene}/270/0_5.wav"]
    for rel in sample:
        assert (root / rel).read_bytes() == (again / rel).read_bytes(), rel
    # a different seed is a different data set
    assert soundbank.synthesize("alarm_1", "alarm", 4).tobytes() != soundbank.synthesize("alarm_1", "alarm", 3).tobytes()


# (azimuth, receiver, source) -> samples, energy per ear, energy centroid per ear (samples), as pyproject's
# pyroomacoustics (0.10.1) makes them; 0.11.0 moved these energies by 7-11 % and the centroids by 10-16 samples
PUBLISHED_RIRS = {(0, 3, 0): (10558, (2.49968, 2.17263), (456.833, 492.097)),
                  (270, 0, 5): (6324, (5.11409, 5.77455), (331.816, 310.431))}


def test_rirs_are_those_the_published_data_and_checkpoints_were_made_with(full_tree):
    """A library release that changes the acoustics fails here in seconds, not in the shipped-checkpoint tests."""
    root, man = full_tree
    scene = man["datasets"][DS]["scenes"][0]
    for (az, receiver, source), (n, energy, centroid) in PUBLISHED_RIRS.items():
        x = read_rir(rir_path(root, DS, scene, az, receiver, source)).astype(np.float64)
        e = (x ** 2).sum(0)
        assert x.shape == (n, 2)
        np.testing.assert_allclose(e, energy, rtol=1e-3)
        np.testing.assert_allclose((np.arange(n)[:, None] * x ** 2).sum(0) / e, centroid, rtol=1e-3)


def test_rirs_from_another_pyroomacoustics_are_never_added_to_a_tree(lazy_tree, tmp_path):
    """A lazy tree's missing RIRs, a resumed `data make` and `data rirs` would mix two simulators: one clear error."""
    src, _ = lazy_tree
    tree = tmp_path / "other"
    shutil.copytree(src, tree)
    man = json.loads((tree / "manifest.json").read_text())
    man["versions"]["pyroomacoustics"] = "0.0.1"
    (tree / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DataError, match=r"made with pyroomacoustics 0\.0\.1 but .* is installed"):
        SoundSpacesData(tree, DS)
    with pytest.raises(UserError, match="cannot resume: .*pyroomacoustics 0.0.1"):
        make_dataset(SMALL, tree, seed=3, rirs="lazy", progress=False, workers=1)
    with pytest.raises(UserError, match="cannot fill: .*pyroomacoustics 0.0.1"):
        fill_shard(tree, DS, progress=False)
    man["versions"]["pyroomacoustics"] = pra.__version__   # the same release: usable
    (tree / "manifest.json").write_text(json.dumps(man))
    assert SoundSpacesData(tree, DS).lazy_rirs


def test_rerun_skips_complete_scenes_and_resumes_incomplete_ones(full_tree, tmp_path):
    out = tmp_path / "resume"
    one = SMALL.with_(num_scenes=1)
    man = make_dataset(one, out, seed=1, progress=False, workers=1)
    scene = man["complete_scenes"][0]
    probe = rir_path(out, DS, scene, 0, 0, 1)
    stamp = probe.stat().st_mtime_ns
    make_dataset(one, out, seed=1, progress=False, workers=1)
    assert probe.stat().st_mtime_ns == stamp           # complete scene untouched
    # pretend the run died mid-scene: the scene is regenerated
    m = json.loads((out / "manifest.json").read_text())
    m["complete_scenes"] = []
    (out / "manifest.json").write_text(json.dumps(m))
    probe.unlink()
    again = make_dataset(one, out, seed=1, progress=False, workers=1)
    assert probe.exists() and again["complete_scenes"] == [scene]


def test_bad_preset_or_out_dir_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="unknown preset"):
        make_dataset("huge", tmp_path / "x")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="not a directory"):
        make_dataset(SMALL, tmp_path / "file", progress=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "thesis.tex").write_text("x")
    with pytest.raises(UserError, match="non-empty"):
        make_dataset(SMALL, tmp_path / "busy", progress=False)
    with pytest.raises(UserError, match="rirs"):
        make_dataset(SMALL, tmp_path / "y", rirs="some")


def test_lazy_tree_has_no_rirs_and_synthesis_equals_full_mode(full_tree, lazy_tree):
    full, _ = full_tree
    lazy, man = lazy_tree
    assert man["datasets"][DS]["rirs"] == "lazy" and not (lazy / "binaural_rirs").exists()
    scene = man["datasets"][DS]["scenes"][1]
    syn = LazyRirSynthesizer(lazy, DS)
    for receiver, source, az in [(2, 0, 0), (0, 2, 90), (5, 5, 180), (7, 3, 270), (1, 0, 270)]:
        got = syn.synthesize(scene, receiver, source, az)
        _, want = wavfile.read(rir_path(full, DS, scene, az, receiver, source))
        assert got.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
        assert rir_path(lazy, DS, scene, az, receiver, source).read_bytes() == \
            rir_path(full, DS, scene, az, receiver, source).read_bytes()
    assert syn.computed_sources == 4          # source 0 served twice from one simulation
    # the whole source batch was cached into the tree
    n = len(_load_graph(lazy, scene))
    assert len(list((lazy / "binaural_rirs" / DS / scene / "0").glob("*_0.wav"))) == n


def _race(root: str, scene: str, source: int, q) -> None:
    q.put(LazyRirSynthesizer(root, DS).synthesize(scene, 1, source, 90).tobytes())


def test_concurrent_lazy_synthesis_never_leaves_a_partial_file(lazy_tree):
    lazy, man = lazy_tree
    scene = man["datasets"][DS]["scenes"][0]
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    procs = [ctx.Process(target=_race, args=(str(lazy), scene, 4, q)) for _ in range(3)]
    for p in procs:
        p.start()
    results = [q.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert len(set(results)) == 1
    folder = lazy / "binaural_rirs" / DS / scene
    assert not [f for f in folder.rglob("*") if f.name.endswith(".tmp")]
    for f in folder.rglob("*_4.wav"):
        sr, data = wavfile.read(f)
        assert sr == 16000 and data.dtype == np.float32 and data.shape[1] == 2
