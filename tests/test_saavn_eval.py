"""`saavn eval` on runs trained in seconds on a small generated tree: the tables, --attacker-from, best.pt, and
one-line errors for bad input."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.app.cli import main
from saavn_common.data import SoundSpacesData
from saavn_common.rl.checkpoint import read_checkpoint, write_checkpoint
from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.evaluation import envs as envmod
from saavn_common.evaluation.tool import build_attacker, load_source
from saavn_common.evaluation.rollouts import evaluate
from saavn_common.rl.networks import AttackerPolicy
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import TrainConfig

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from shared_trees import tiny_four_episode_tree

SPLIT = "test_telephone"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tiny_four_episode_tree(tmp_path_factory)


def _train(data_root: Path, out: Path, variant: str, hidden: int | None = None) -> Path:
    model = ModelConfig.preset("small")
    if hidden:
        model = dataclasses.replace(model, hidden_size=hidden)
    cfg = TrainConfig(variant=variant, steps=16, num_envs=2, seed=3, eval_episodes=2, model=model,
                      ppo=dataclasses.replace(PPOConfig(), num_steps=8, threads=1), device="cpu",
                      env=dataclasses.replace(TrainConfig().env, max_steps=20))
    LocalTrainer(SoundSpacesData(data_root, cfg.dataset), cfg, out).run()
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def runs(data_root, tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("runs")
    return {"avn": _train(data_root, tmp / "avn", "avn"), "pvc": _train(data_root, tmp / "pvc", "saavn:PVC")}


def _eval(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["eval", "--episodes", "2", "--seeds", "2", "--num-envs", "2", "--split", SPLIT, *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_eval_writes_nonempty_tables(data_root, runs, tmp_path, capsys):
    envs = "clean,P_fix,V_fix,PVC_random,P_learned,PVC_learned"
    rc, out, _ = _eval(capsys, "--checkpoint", str(runs["avn"]), "--attacker-from", str(runs["pvc"]),
                       "--data-root", str(data_root), "--envs", envs, "--out", str(tmp_path / "o"), "--random-baseline")
    assert rc == 0
    md = (tmp_path / "o" / "eval.md").read_text()
    assert md == out and "| avn | PVC_learned |" in md and "| random (baseline) | clean |" in md
    assert "`V_fix`: P fix (stay after a random start), V=0.1, C=person6 — the same environment as P_fix" in md
    rows = list(csv.DictReader((tmp_path / "o" / "eval.csv").open()))
    assert len(rows) == 2 * 6 and {r["env"] for r in rows} == set(envs.split(","))
    rep = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert rep["attacker_variant"] == "saavn:PVC" and rep["seeds"] == [1, 2] and rep["protocol"]["cat_fix"] == "person6"
    for e in rep["envs"]:
        m = e["policies"]["agent"]["metrics"]
        assert e["episodes"] == 4 and len(e["policies"]["agent"]["per_seed"]) == 2
        assert 0.0 <= m["spl"]["mean"] <= 1.0 and m["spl"]["se_seeds"] is not None and m["reward"]["se"] >= 0.0
    fixes = {e["env"]: e["policies"]["agent"]["per_seed"] for e in rep["envs"]}
    assert fixes["P_fix"] == fixes["V_fix"]  # one environment, played once


def test_attacker_from_plays_the_other_runs_attacker(data_root, runs, capsys):
    """The AVN agent's PVC_learned cell is exactly what the SAAVN run's attacker network gives it."""
    rc, out, _ = _eval(capsys, "--checkpoint", str(runs["avn"]), "--attacker-from", str(runs["pvc"]),
                       "--data-root", str(data_root), "--envs", "PVC_learned", "--seeds", "1", "--json")
    assert rc == 0
    got = json.loads(out)["envs"][0]["policies"]["agent"]["per_seed"][0]
    dev = torch.device("cpu")
    data = SoundSpacesData(data_root, "mp3d")
    avn, pvc = load_source(runs["avn"], dev), load_source(runs["pvc"], dev)
    attacker = build_attacker(pvc, avn.cfg.env, data, SPLIT, dev)
    want_state = read_checkpoint(runs["pvc"], dev)["attacker"]
    assert all(torch.equal(v, want_state[k]) for k, v in attacker.state_dict().items() if k in want_state)
    from saavn_common.evaluation.tool import build_agent
    agent = build_agent(avn, data, SPLIT, dev)
    cfg, _ = envmod.protocol_env("PVC_learned", avn.cfg.env, 1)
    torch.manual_seed(1)
    with torch.no_grad():
        ref = evaluate(data, SPLIT, cfg, agent, attacker, 2, 2, 1, dev)
    assert got["spl"] == ref["spl"]["mean"] and got["reward"] == pytest.approx(ref["reward"]["mean"])


def test_best_checkpoint_of_the_evaluator_loads(data_root, runs, tmp_path, capsys):
    st = read_checkpoint(runs["pvc"], torch.device("cpu"))
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    best.parent.mkdir(parents=True)
    write_checkpoint(best, {"agent": st["agent"], "attacker": st["attacker"], "config": st["config"],
                            "best": {"version": 3, "steps": 16, "spl": 0.0}})
    rc, out, _ = _eval(capsys, "--checkpoint", str(best), "--data-root", str(data_root), "--envs",
                       "clean,C_learned", "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["steps"] == 16 and [e["env"] for e in rep["envs"]] == ["clean", "C_learned"]
    assert rep["attacker_from"] == str(best)  # its own attacker


def test_bad_input_is_one_line(data_root, runs, tmp_path, capsys):
    # an attacker of another architecture: a wider attacker net saved under the PVC run's config
    st = read_checkpoint(runs["pvc"], torch.device("cpu"))
    cfg = st["config"]
    probe = AttackerPolicy({"depth": ((64, 64, 1), np.dtype(np.float32)), "spectrogram": ((65, 26, 2), np.dtype(np.float32))},
                           dataclasses.replace(ModelConfig.preset("small"), hidden_size=24), {"pos": 4, "vol": 11,
                                                                                               "cat": 3}, 1)
    wrong = tmp_path / "wrong.pt"
    write_checkpoint(wrong, {**st, "attacker": probe.state_dict(), "config": cfg})
    base = ["--data-root", str(data_root)]
    cases = [
        (["--checkpoint", str(tmp_path / "none.pt"), *base], "no checkpoint at"),
        (["--checkpoint", str(runs["avn"]), "--attacker-from", str(wrong), *base, "--envs", "P_learned"],
         "does not fit"),
        (["--checkpoint", str(runs["avn"]), *base, "--envs", "clean,Q_fix"], "unknown evaluation env"),
        (["--checkpoint", str(runs["avn"]), *base, "--split", "test_nowhere"], "is not in"),
        (["--checkpoint", str(runs["avn"]), *base, "--envs", "PVC_learned"], "--attacker-from"),
        (["--checkpoint", str(runs["pvc"]), "--attacker-from", str(runs["avn"]), *base], "no learned attacker"),
        (["--checkpoint", str(runs["avn"]), "--data-root", str(tmp_path / "nodata")], "does not exist"),
    ]
    for args, needle in cases:
        rc, out, err = _eval(capsys, *args)
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in err, (args, err)


def test_attacker_from_a_run_of_other_head_shapes(data_root, runs, tmp_path, capsys):
    """An agent saved before the SoundSpaces-exact keys (its config loads with the old 'all sounds' category head)
    faces a new run's attacker (category head over the heard pool): the learned env takes the attacker run's
    head shapes, not the agent run's."""
    st = read_checkpoint(runs["avn"], torch.device("cpu"))
    old = json.loads(json.dumps(st["config"]))
    for key in ("cat_pool", "slide_head", "cat_head"):
        old["env"]["attacker"].pop(key, None)
    legacy = tmp_path / "legacy" / "checkpoint.pt"
    legacy.parent.mkdir()
    write_checkpoint(legacy, {**st, "config": old})
    assert load_source(legacy, torch.device("cpu")).cfg.env.attacker.cat_head == "all"
    assert load_source(runs["pvc"], torch.device("cpu")).cfg.env.attacker.cat_head != "all"
    rc, out, err = _eval(capsys, "--checkpoint", str(legacy), "--attacker-from", str(runs["pvc"]),
                         "--data-root", str(data_root), "--envs", "PVC_learned", "--json")
    assert rc == 0, err
    assert [e["env"] for e in json.loads(out)["envs"]] == ["PVC_learned"]


def test_thread_count_changes_no_score(data_root, runs, capsys):
    """`saavn eval --threads` defaults to 1 (a second thread only spins on these small batches); the table is the
    same whatever the thread count, so cells scored with torch's default (all cores) still reproduce."""
    tables = []
    for threads in ("1", "2"):
        rc, out, _ = _eval(capsys, "--checkpoint", str(runs["pvc"]), "--data-root", str(data_root), "--envs",
                           "clean,PVC_learned", "--threads", threads, "--json")
        assert rc == 0
        tables.append([e["policies"] for e in json.loads(out)["envs"]])
    torch.set_num_threads(1)
    assert tables[0] == tables[1]


def test_eval_logs_each_seed_and_episode_progress(data_root, runs, capsys, caplog, monkeypatch):
    """A 1 020-episode cell plays for tens of minutes: stderr says how far it is, per seed and in between."""
    from saavn_common.evaluation import tool

    monkeypatch.setattr(tool, "_progress_line",
                        lambda what, every_s=60.0, f=tool._progress_line: f(what, every_s=0.0))
    with caplog.at_level("INFO", logger=tool.log.name):
        rc, _, _ = _eval(capsys, "--checkpoint", str(runs["avn"]), "--data-root", str(data_root), "--envs", "clean")
    assert rc == 0
    lines = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("clean seed 1 (1/2): SPL ") and "over 2 episodes in" in m for m in lines), lines
    assert any(m.startswith("clean seed 2 (2/2): SPL ") for m in lines), lines
    assert "clean seed 2 (2/2): 2/2 episodes" in lines, lines
