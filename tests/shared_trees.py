"""Generated trees shared by several test modules (and by the xdist workers of one session, under a file lock)."""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import get_preset

# one tiny scene, 4 episodes per split, lazy RIRs: the evaluator and `saavn eval` tests
TINY_FOUR = get_preset("tiny").with_(num_scenes=1, episodes={k: 4 for k in get_preset("tiny").episodes})


def tiny_four_episode_tree(tmp_path_factory) -> Path:
    """Generated once per test run and shared by the xdist workers (file lock); lazy RIRs fill in as used."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root = shared / "evaluator-data" / "tiny1"
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.parent / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        man = root / "manifest.json"
        if not (man.is_file() and json.loads(man.read_text()).get("status") == "complete"):
            make_dataset(TINY_FOUR, root, seed=0, rirs="lazy", progress=False, workers=1)
    return root
