"""`saavn report` on runs trained in seconds: report.md with the matrix (rows per run + Random + seed means, best in
bold), valid PNGs (learning curves, sweep, trajectory maps from a real rollout), grouped robustness columns, and
one line for a directory that is not a run."""

from __future__ import annotations

import dataclasses
import re
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from services.app.cli import main
from saavn_common.data import SoundSpacesData
from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.evaluation.results import ResultRow
from services.app.report import build_report
from services.app.report_eval import EvalPlan, record_pairs
from services.app.report_matrix import MAIN, SWEEP, env_group, render_matrix
from services.app.report_sources import load_run
from saavn_common.rl.train_local import LocalTrainer
from saavn_common.run_config import TrainConfig

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from shared_trees import tiny_four_episode_tree

SPLIT = "test_telephone"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tiny_four_episode_tree(tmp_path_factory)


def _train(data_root: Path, out: Path, variant: str, seed: int) -> Path:
    cfg = TrainConfig(variant=variant, steps=16, num_envs=2, seed=seed, eval_episodes=2,
                      model=ModelConfig.preset("small"), ppo=dataclasses.replace(PPOConfig(), num_steps=8, threads=1),
                      device="cpu", env=dataclasses.replace(TrainConfig().env, max_steps=20))
    trainer = LocalTrainer(SoundSpacesData(data_root, cfg.dataset), cfg, out)
    trainer.run()
    from saavn_common.atomic import atomic_write_text
    from saavn_common.rl.train_local import final_evaluation
    import json
    atomic_write_text(out / "eval.json", json.dumps(final_evaluation(trainer, 2)))  # what `saavn train` writes
    return out


@pytest.fixture(scope="module")
def runs(data_root, tmp_path_factory) -> list[Path]:
    tmp = tmp_path_factory.mktemp("report_runs")
    return [_train(data_root, tmp / "avn3", "avn", 3), _train(data_root, tmp / "avn4", "avn", 4),
            _train(data_root, tmp / "pvc3", "saavn:PVC", 3)]


def _png_ok(path: Path, min_px: int = 200) -> None:
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5_000, path
    img = mpimg.imread(path)
    assert img.shape[0] >= min_px and img.shape[1] >= min_px and float(np.std(img)) > 0.01, path


def _table(md: str, after: str) -> list[list[str]]:
    """The rows (cells split) of the first Markdown table following the line ``after``."""
    lines = md[md.index(after):].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| "))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return [rows[0]] + rows[2:]


def test_report_from_the_runs_own_results(data_root, runs, tmp_path):
    plan = EvalPlan(data_root, SPLIT, num_envs=2, device="cpu")
    path = build_report(runs, tmp_path / "rep", plan, trajectories=1)
    md = path.read_text()
    rows = _table(md, "## Evaluation matrix")
    assert rows[0] == ["policy", "steps", "clean", "attacked_random", "attacked_own"]
    assert [r[0] for r in rows[1:]] == ["avn seed 3", "avn seed 4", "saavn:PVC seed 3", "Random"]
    cell = re.compile(r"\**[0-9.±–]+\**( / \**[-0-9.±–]+\**)?")
    assert all(cell.fullmatch(c) or c == "–" for r in rows[1:] for c in r[2:])
    assert rows[1][4] == "–" and rows[3][4] != "–"  # only the SAAVN run has its own attacker
    agg = _table(md, "Mean ± s.e. over seeds")
    assert agg[1][0] == "avn (mean of 2 seeds: 3, 4)" and agg[-1][0] == "Random"
    assert "local trainer's final evaluation" in md
    _png_ok(tmp_path / "rep" / "learning_curves.png")
    maps = sorted((tmp_path / "rep").glob("trajectory_*.png"))
    assert len(maps) == 2 and all(f"]({p.name})" in md for p in maps)  # one episode for each of the two variants
    for p in maps:
        _png_ok(p, 300)
    # fit for a paper: every figure also as vector PDF, PNGs at >= 150 dpi
    from PIL import Image
    for p in [tmp_path / "rep" / "learning_curves.png", *maps]:
        assert p.with_suffix(".pdf").read_bytes()[:5] == b"%PDF-", p
        assert min(Image.open(p).info["dpi"]) >= 150, p


def test_evaluate_fills_the_matrix_and_the_sweep(data_root, runs, tmp_path, capsys):
    out = tmp_path / "rep"
    rc = main(["report", *map(str, runs[:2]), "--out", str(out), "--evaluate", "--data-root", str(data_root),
               "--split", SPLIT, "--envs", "clean,PVC_random,PVC_fix[motion=sliding]", "--sweep", "--episodes", "2",
               "--trajectories", "0", "--device", "cpu"])
    assert rc == 0, capsys.readouterr().err
    md = (out / "report.md").read_text()
    rows = _table(md, "## Evaluation matrix")
    assert rows[0][2:] == ["clean", "PVC_random"] and rows[-1][0] == "Random"
    sweep = _table(md, f"### {SWEEP}")
    assert sweep[0][2:] == [f"PVC_fix[V={v}]" for v in ("0.1", "0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9")]
    rob = _table(md, "### robustness: motion")
    assert rob[0][2:] == ["PVC_fix[motion=sliding]"]
    _png_ok(out / "attack_sweep.png")
    assert (out / "evals" / "00_avn3" / "eval.json").is_file() and "saavn report --evaluate" in md
    assert "Trajectory maps" not in md


def test_best_cell_is_bold():
    def row(spl: float, r: float) -> ResultRow:
        return ResultRow("x", 0, SPLIT, "clean", 10, {"spl": spl, "spl_se": 0.01, "r_mean": r, "r_mean_se": 0.5})
    rows = OrderedDict([("a", {"clean": row(0.5, 3.0)}), ("b", {"clean": row(0.7, 1.0)}), ("Random", {})])
    md = render_matrix(rows, ["clean"])
    lines = md.splitlines()
    assert lines[2] == "| a | – | 0.500±0.010 / **3.0±0.5** |"
    assert lines[3] == "| b | – | **0.700±0.010** / 1.0±0.5 |" and lines[4] == "| Random | – | – |"
    tie = render_matrix(OrderedDict([("a", {"clean": row(0.0, 1.0)}), ("b", {"clean": row(0.0, 1.0)})]), ["clean"])
    assert "**" not in tie  # nothing to single out


def test_env_groups():
    assert env_group("clean") == env_group("PVC_learned") == env_group("attacked_random") == MAIN
    assert env_group("P_learned[V=0.3]") == SWEEP
    assert env_group("PVC_fix[V=0.9,motion=sliding]") == "robustness: motion, v"
    assert env_group("clean[depth_noise=0.1]") == "robustness: depth_noise"
    assert env_group("blind") == "robustness: blind"


def test_trajectory_map_from_a_real_rollout(data_root, runs):
    res = load_run(runs[2])
    pairs = record_pairs(res, EvalPlan(data_root, SPLIT, num_envs=2, device="cpu"), 2, None)
    assert len(pairs) == 2
    scene_nodes = None
    for (clean, cs), (att, ascene) in pairs:
        scene_nodes = set(cs["nodes"])
        assert clean.episode_id == att.episode_id and clean.goal_node == att.goal_node
        assert clean.agent["nodes"][0] == att.agent["nodes"][0]  # the same start
        assert att.env == "PVC_learned" and clean.env == "clean" and not clean.attackers
        assert len(clean.agent["nodes"]) == len(clean.actions) + 1 and set(clean.agent["nodes"]) <= scene_nodes
        track = att.attackers[0]
        assert len(track["nodes"]) == len(att.actions) + 1 and set(track["nodes"]) <= set(ascene["nodes"])
    assert scene_nodes and len(cs["edges"]) > 0


def test_not_a_run_is_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc = main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "is not a run directory" in err
    assert not (tmp_path / "o" / "report.md").exists()


def test_a_checkpoint_file_is_a_run_whose_numbers_come_from_evaluate(data_root, runs, tmp_path, capsys):
    import shutil

    ckpt = tmp_path / "shipped" / "pvc-s3.pt"  # a shipped checkpoint: no run directory beside it
    ckpt.parent.mkdir()
    shutil.copy(runs[2] / "checkpoint.pt", ckpt)
    res = load_run(ckpt)
    assert (res.variant, res.seed, res.checkpoint, res.curve, res.cells) == ("saavn:PVC", 3, ckpt, [], {})
    out = tmp_path / "rep"
    rc = main(["report", str(ckpt), str(runs[0]), "--out", str(out), "--evaluate", "--data-root", str(data_root),
               "--split", SPLIT, "--envs", "clean,PVC_random", "--episodes", "2", "--trajectories", "0",
               "--device", "cpu"])
    assert rc == 0, capsys.readouterr().err
    md = (out / "report.md").read_text()
    rows = _table(md, "## Evaluation matrix")
    assert sorted(r[0] for r in rows[1:]) == ["Random", "avn seed 3", "saavn:PVC seed 3"]
    assert "## Final scores" in md and "](final_scores.png)" in md
    _png_ok(out / "final_scores.png")
    assert (out / "final_scores.pdf").read_bytes()[:5] == b"%PDF-"


def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path, capsys):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["report", str(bad), "--out", str(tmp_path / "rep")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot read checkpoint" in err[0]


def test_a_run_started_from_a_trained_agent_is_its_own_group():
    """init_agent runs are not averaged into the curves of their variant trained from initialisation."""
    from services.app.report_sources import variant_label

    assert variant_label({"variant": "saavn:PVC"}) == "saavn:PVC"
    assert variant_label({"variant": "saavn:PVC", "init_agent": ""}) == "saavn:PVC"
    assert variant_label({"variant": "saavn:PVC", "init_agent": "avn-s2.pt"}) == "saavn:PVC (from a trained agent)"


def test_runs_of_one_variant_with_another_learning_rate_are_their_own_group(tmp_path):
    """Two recipes of one variant (here the learning rate) are never averaged; seeds of one recipe stay together."""
    from services.app.report_sources import RunResults, distinguish

    def run(seed, lr):
        cfg = {"variant": "saavn:PVC", "seed": seed, "init_agent": f"avn-s{seed}.pt", "ppo": {"lr": lr, "epochs": 4}}
        return RunResults(tmp_path, "saavn:PVC (from a trained agent)", seed, 0, "val", tmp_path, config=cfg)
    runs = [run(0, 2e-3), run(2, 2e-3), run(0, 2.5e-4), run(2, 2.5e-4)]
    distinguish(runs)
    assert [r.variant for r in runs] == ["saavn:PVC (from a trained agent), ppo.lr=0.002"] * 2 + [
        "saavn:PVC (from a trained agent), ppo.lr=0.00025"] * 2
    same = [run(0, 2e-3), run(1, 2e-3)]
    distinguish(same)
    assert {r.variant for r in same} == {"saavn:PVC (from a trained agent)"}
