"""Batched rendering and the optional RIR spectra index change no bit of the observations; the index is sparse,
filled lazily by concurrent workers, checked by CRC, and ignored when the tree changed."""

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import get_preset
from saavn_common.env import AttackerConfig, EnvConfig, VectorEnv, rir_index
from saavn_common.env.random_policy import RandomPolicy

# one 12-node house at 16 kHz with every RIR on disk (~4 s to generate)
SMALL = get_preset("tiny").with_(num_scenes=1, house_cells=((4, 4), (3, 3)), min_room_cells=2, max_room_cells=4,
                                 episodes={k: 4 for k in get_preset("tiny").episodes})


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("rirspec")
    make_dataset(SMALL, root, seed=0, progress=False, workers=1)
    return root


def rollout(root, render_batch: int, index, steps: int = 40, num_envs: int = 3) -> tuple[str, VectorEnv]:
    cfg = EnvConfig(num_attackers=1, render_batch=render_batch, attacker=AttackerConfig())
    env = VectorEnv(SoundSpacesData(root, "mp3d"), "train_telephone", num_envs=num_envs, cfg=cfg, seed=7,
                    rir_index=index)
    pol, h = RandomPolicy(2), hashlib.sha256()
    h.update(env.reset()["spectrogram"].tobytes())
    for _ in range(steps):
        obs, rew, done, _ = env.step(pol.act(env.on_goal()))
        for a in (obs["spectrogram"], obs["depth"], rew, done):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest(), env


def test_batched_render_is_bit_identical_to_the_per_env_path(tree):
    want, _ = rollout(tree, 0, False)
    for rb in (1, 2, 4):
        got, env = rollout(tree, rb, False)
        assert got == want, f"render_batch={rb} changed the observations"
    assert env.renderer.stats["misses"] > 0 and env.renderer.stats["hits"] > 0


def test_lazy_index_is_filled_by_the_env_and_changes_nothing(tree):
    want, _ = rollout(tree, 0, False)
    subprocess.run([sys.executable, "-m", "services.app.cli", "env", "rir-index", "--data-root", str(tree),
                    "--dataset", "mp3d", "--lazy"], check=True, capture_output=True)
    path = next(rir_index.index_dir(tree, "mp3d").glob("*.rirspec"))
    assert path.stat().st_blocks * 512 < 64 << 10  # sparse: nothing stored yet
    got, env = rollout(tree, 4, None)  # None: found under the data root
    idx = env.renderer.rir_index
    assert got == want and idx is not None and idx.stats["filled"] > 0
    again, env2 = rollout(tree, 4, None)
    assert again == want and env2.renderer.rir_index.stats["hits"] > 0
    rep = rir_index.verify(tree, "mp3d")
    assert rep[0]["checked"] >= idx.stats["filled"] and rep[0]["bad_cleared"] == 0


def test_full_index_concurrent_fill_crc_and_stale_tree(tree, tmp_path):
    want, _ = rollout(tree, 0, False)
    out = subprocess.run([sys.executable, "-m", "services.app.cli", "env", "rir-index", "--data-root", str(tree),
                          "--dataset", "mp3d", "--lazy"], check=True, capture_output=True, text=True)
    assert "filled=0" in out.stdout
    # two worker processes fill the same empty index at once
    code = ("import sys; sys.path.insert(0, %r); import test_env_rir_index as t; "
            "print(t.rollout(%r, 4, None, steps=60)[0])" % (os.path.dirname(__file__), str(tree)))
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    hashes = [p.communicate(timeout=120)[0].strip().splitlines()[-1] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert hashes[0] == hashes[1] == rollout(tree, 0, False, steps=60)[0]
    rep = rir_index.verify(tree, "mp3d")[0]
    assert rep["checked"] > 0 and rep["bad_cleared"] == 0
    # a torn slot (power loss) is found by its CRC and cleared; the env then recomputes it
    path = next(rir_index.index_dir(tree, "mp3d").glob("*.rirspec"))
    sc = rir_index.SceneSpectra.open(path, True)
    i = int(np.flatnonzero(sc.table[:, 0] == rir_index.FILLED)[0])
    os.pwrite(sc.fd, b"\x00" * 64, sc.slot_off + i * sc.slot_bins * 8)
    sc.close()
    assert rir_index.verify(tree, "mp3d")[0]["bad_cleared"] == 1
    assert rollout(tree, 4, None)[0] == want
    # an index of another tree (its manifest changed) is ignored, with a warning
    man = tree / "manifest.json"
    old = man.read_text()
    try:
        man.write_text(json.dumps({**json.loads(old), "seed": 99}))
        got, env = rollout(tree, 4, None)
        assert got == want and env.renderer.rir_index.stats["hits"] == 0
    finally:
        man.write_text(old)


def test_rir_index_cli_bad_scene_is_one_line_error(tree):
    p = subprocess.run([sys.executable, "-m", "services.app.cli", "env", "rir-index", "--data-root", str(tree),
                        "--dataset", "mp3d", "--scene", "nope"], capture_output=True, text=True)
    assert p.returncode != 0 and "Traceback" not in p.stderr and "nope" in p.stderr


def test_evaluation_uses_the_trees_index_and_scores_the_same(tree, tmp_path):
    """saavn eval plays a subset of a split (an EnvSource without a root): it must still find the tree's index."""
    import shutil

    import torch

    from saavn_common.evaluation.rollouts import evaluate

    root = tmp_path / "tree"
    shutil.copytree(tree, root, ignore=shutil.ignore_patterns("rir_spectra"))
    cfg = EnvConfig(num_attackers=1, attacker=AttackerConfig())

    def score() -> dict:
        return evaluate(SoundSpacesData(root, "mp3d"), "train_telephone", cfg, None, None, episodes=3, num_envs=2,
                        seed=5, device=torch.device("cpu"))

    want = score()
    subprocess.run([sys.executable, "-m", "services.app.cli", "env", "rir-index", "--data-root", str(root),
                    "--dataset", "mp3d", "--lazy"], check=True, capture_output=True)
    path = next(rir_index.index_dir(root, "mp3d").glob("*.rirspec"))
    empty = path.stat().st_blocks
    assert score() == want
    assert path.stat().st_blocks > empty  # the evaluation filled slots of the index
    assert score() == want  # and scores the same reading them back
