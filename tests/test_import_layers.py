"""The layers hold (issue 21): the library (``saavn_common``) imports no service and no application module, a
service imports no other service and not the application (``services/app``), and no modules import each other
round a loop. Measured by ``bench/structure.py``, the script docs/architecture.md quotes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _structure():
    spec = importlib.util.spec_from_file_location("saavn_bench_structure", ROOT / "bench" / "structure.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_no_import_goes_against_the_layers():
    st = _structure()
    g, lines = st.graph()
    assert "services.app.cli" in g and "saavn_common.rl.parts" in g  # the graph is the real tree's
    assert st.wrong_way(g, lines) == []


def test_no_import_cycles_between_modules():
    st = _structure()
    g, _ = st.graph()
    assert st.cycles(g) == []


def test_the_measure_sees_a_wrong_way_import_and_a_cycle():
    """The checks above are not vacuous: an edge library -> application and a two-module loop are caught."""
    st = _structure()
    g, lines = st.graph()
    g.add_edge("saavn_common.rl.ppo", "services.app.cli")
    g.add_edge("saavn_common.rl.networks", "saavn_common.rl.ppo")
    g.add_edge("services.learner.learner", "services.sim_worker.worker")
    lines[("saavn_common.rl.ppo", "services.app.cli")] = 1
    lines[("services.learner.learner", "services.sim_worker.worker")] = 1
    bad = st.wrong_way(g, lines)
    assert any(b.startswith("saavn_common.rl.ppo -> services.app.cli") for b in bad)
    assert any(b.startswith("services.learner.learner -> services.sim_worker.worker") for b in bad)
    assert any({"saavn_common.rl.ppo", "saavn_common.rl.networks"} <= set(c) for c in st.cycles(g))
