"""The held-out benchmark's published cells reproduce: shipped AVN and SAAVN:PVC checkpoints re-scored on a freshly
generated `heldout` tree, on **all** test episodes of the six test houses, against the cells docs/results.md
publishes, within 2 s.e.: the headline's runs (docs/results/checkpoints/heldout-std/avn-s2.pt and pvcjoinlr-s2.pt,
cells in docs/results/heldout-std/test/*.json, each holding the `saavn eval` command that made it).

The tree is made with lazy RIRs (the skeleton in seconds; each RIR synthesised by the same generator on first use),
so the test pays only for the RIRs its episodes hear. Run by .ci/run (`make test-learning`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from saavn_common.data.generate.make import make_dataset

pytestmark = [pytest.mark.learning, pytest.mark.timeout(1500)]

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results"
# (shipped checkpoint, published cell file, env, --num-envs it was scored with): the cheapest cell of each run that
# still plays every test episode
# (the first batch's heldout/avn-s0 PVC_random and heldout/pvc-s0 clean cells were checked here up to f7527c1; they
# gave way to the headline's, to keep CI inside its time)
CELLS = {
    "heldout-std/avn-s2": ("heldout-std/test/avn-s2-clean.json", "clean", 4),  # saavn eval's default --num-envs
    "heldout-std/pvcjoinlr-s2": ("heldout-std/test/pvcjoinlr-s2.json", "clean", 4),
}


@pytest.fixture(scope="module")
def fresh_heldout(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "heldout"
    make_dataset("heldout", root, rirs="lazy", progress=False)
    return root


@pytest.mark.parametrize("run", sorted(CELLS))
def test_shipped_heldout_checkpoints_reproduce_the_published_cells(fresh_heldout, run):
    cell, env, num_envs = CELLS[run]
    pub = json.loads((DOCS / cell).read_text())
    [published] = [e for e in pub["envs"] if e["env"] == env]
    assert pub["scenes"]["kind"] == "unseen" and pub["scenes"]["trained_in"] == 0  # test houses never trained in
    cmd = [sys.executable, "-m", "services.app.cli", "eval", "--checkpoint", str(DOCS / "checkpoints" / f"{run}.pt"),
           "--data-root", str(fresh_heldout), "--split", pub["split"], "--envs", env, "--episodes",
           str(pub["episodes"]), "--seeds", str(len(pub["seeds"])), "--seed", str(pub["seeds"][0]), "--num-envs",
           str(num_envs), "--threads", "1", "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1400)
    assert out.returncode == 0, out.stderr[-2000:]
    [got] = [e for e in json.loads(out.stdout)["envs"] if e["env"] == env]
    assert got["episodes"] == published["episodes"] == 1020 * len(pub["seeds"])  # every distinct test episode
    for m in ("spl", "success"):
        g, p = got["policies"]["agent"]["metrics"][m], published["policies"]["agent"]["metrics"][m]
        # the s.e. over episodes: with 2 seeds the s.e. over their means can be near 0 by chance
        tol = 2 * max(p.get("se_episodes") or p["se"], g.get("se_episodes") or g["se"], 1e-3)
        assert abs(g["mean"] - p["mean"]) <= tol, (run, env, m, g, p)
