"""The held-out benchmark's published cells reproduce: one shipped AVN and one shipped SAAVN:PVC checkpoint
(docs/results/checkpoints/heldout/) re-scored on a freshly generated `heldout` tree, on **all** test episodes of
the six test houses, against the cells docs/results.md publishes (docs/results/heldout/test/*/eval.json), within
2 s.e.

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
SHIP = DOCS / "checkpoints" / "heldout"
# checkpoint -> (published report, env): the cheapest cell of each that still plays every test episode
CELLS = {"avn-s0": ("avn-s0-819k-attacked", "PVC_random"), "pvc-s0": ("pvc-s0-clean", "clean")}


@pytest.fixture(scope="module")
def fresh_heldout(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "heldout"
    make_dataset("heldout", root, rirs="lazy", progress=False)
    return root


@pytest.mark.parametrize("run", sorted(CELLS))
def test_shipped_heldout_checkpoints_reproduce_the_published_cells(fresh_heldout, run):
    report, env = CELLS[run]
    pub = json.loads((DOCS / "heldout" / "test" / report / "eval.json").read_text())
    [published] = [e for e in pub["envs"] if e["env"] == env]
    assert pub["scenes"]["kind"] == "unseen" and pub["scenes"]["trained_in"] == 0  # test houses never trained in
    cmd = [sys.executable, "-m", "services.app.cli", "eval", "--checkpoint", str(SHIP / f"{run}.pt"), "--data-root",
           str(fresh_heldout), "--split", pub["split"], "--envs", env, "--episodes", str(pub["episodes"]),
           "--seeds", str(len(pub["seeds"])), "--seed", str(pub["seeds"][0]), "--num-envs", "8", "--threads", "1",
           "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1400)
    assert out.returncode == 0, out.stderr[-2000:]
    [got] = [e for e in json.loads(out.stdout)["envs"] if e["env"] == env]
    assert got["episodes"] == published["episodes"] == 1020   # every distinct test episode
    for m in ("spl", "success"):
        g, p = got["policies"]["agent"]["metrics"][m], published["policies"]["agent"]["metrics"][m]
        tol = 2 * max(p["se"], g["se"], 1e-3)
        assert abs(g["mean"] - p["mean"]) <= tol, (run, env, m, g, p)
