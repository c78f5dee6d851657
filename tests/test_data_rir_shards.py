"""`saavn data rirs --shard I/N`: shards from separate processes fill one tree with the same files as one process,
resume after an interruption, and report progress per shard."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate.lazy import LazyRirSynthesizer
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.writer import batch_marker, rir_path

from fast_preset import FAST_SMALL

DS = "mp3d"


@pytest.fixture(scope="module")
def skeleton(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("skel") / "t"
    make_dataset(FAST_SMALL, out, seed=4, rirs="lazy", progress=False, workers=1)
    return out


def _rirs(root: Path, shard: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.app.cli", "data", "rirs", "--data-root", str(root),
                             "--dataset", DS, "--shard", shard, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _files(root: Path) -> dict[str, bytes]:
    base = root / "binaural_rirs"
    return {str(p.relative_to(base)): p.read_bytes() for p in sorted(base.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_two_shard_processes_write_the_same_files_as_one(skeleton, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    shutil.copytree(skeleton, one)
    shutil.copytree(skeleton, two)
    p = _rirs(one, "0/1")
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert "tree complete" in out
    procs = [_rirs(two, "0/2"), _rirs(two, "1/2")]   # concurrently, on the same root
    for q in procs:
        out, err = q.communicate(timeout=600)
        assert q.returncode == 0, err
    a, b = _files(one), _files(two)
    nodes = [LazyRirSynthesizer(one, DS).num_nodes(s) for s in SoundSpacesData(one, DS).scene_names]
    assert len(a) == sum(4 * n * n for n in nodes) and not [k for k in a if k.endswith(".tmp")]
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    for root in (one, two):
        man = json.loads((root / "manifest.json").read_text())
        assert man["datasets"][DS]["rirs_complete"] is True
        assert SoundSpacesData(root, DS).lazy_rirs is False   # a filled tree is served like a full one
    progress = {f.name: json.loads(f.read_text()) for f in (two / "rir_shards" / DS).iterdir()}
    assert set(progress) == {"shard-0-of-2.json", "shard-1-of-2.json"}
    assert [p["done"] for p in progress.values()] == [p["total"] for p in progress.values()]
    assert sum(p["total"] for p in progress.values()) == sum(nodes)   # one batch per source node


@pytest.mark.slow
def test_an_interrupted_shard_resumes_and_recomputes_only_incomplete_batches(skeleton, tmp_path):
    root = tmp_path / "t"
    shutil.copytree(skeleton, root)
    p = _rirs(root, "0/1")
    assert p.wait(timeout=600) == 0
    want = _files(root)
    scene = SoundSpacesData(root, DS).scene_names[0]
    n = LazyRirSynthesizer(root, DS).num_nodes(scene)
    r, az = batch_marker(n)
    # an interrupted batch: some files written, the marker (written last) not yet
    rir_path(root, DS, scene, az, r, 2).unlink()
    rir_path(root, DS, scene, 0, 1, 2).unlink()
    man = json.loads((root / "manifest.json").read_text())
    man["datasets"][DS].pop("rirs_complete")
    (root / "manifest.json").write_text(json.dumps(man))
    q = _rirs(root, "0/1")
    out, err = q.communicate(timeout=600)
    assert q.returncode == 0, err
    assert "(1 computed now" in out
    assert _files(root) == want


def test_bad_shard_specs_and_trees_are_one_line_errors(skeleton, tmp_path):
    for spec in ("2/2", "x", "1/0"):
        q = _rirs(skeleton, spec)
        out, err = q.communicate(timeout=60)
        assert q.returncode != 0 and "Traceback" not in err and "--shard" in err
    q = _rirs(tmp_path, "0/1")
    out, err = q.communicate(timeout=60)
    assert q.returncode != 0 and "Traceback" not in err
    assert os.listdir(tmp_path) == []
