"""The figures' statistics and geometry: mean ± 95 % bootstrap band over seeds, one quantity per figure, walls from
the navigation graph."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.app.episode_map import grid_size_of, wall_segments
from services.app.curve_stats import bootstrap_band, curve_quantity, variant_bands
from services.app.report_sources import RunResults


def _run(tmp_path: Path, name: str, variant: str, seed: int, spl: list[float], evaluated: bool) -> RunResults:
    d = tmp_path / name
    (d / "eval").mkdir(parents=True)
    curve = [{"step": 100 * (i + 1), "spl": v, "success": v} for i, v in enumerate(spl)]
    if evaluated:
        rows = [{"run_id": name, "policy_version": i + 1, "split": "val_telephone", "env": "clean",
                 "variant": variant, "steps": 100 * (i + 1), "episodes": 4, "time": float(i),
                 "metrics": {"spl": v / 2, "success": v / 2}} for i, v in enumerate(spl)]
        (d / "eval" / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return RunResults(d, variant, seed, curve[-1]["step"], "test_telephone", d / "checkpoint.pt", curve=curve)


def test_bootstrap_band_brackets_the_seed_mean_and_is_the_line_for_one_seed():
    curves = np.array([[0.1, 0.2, 0.5], [0.3, 0.4, 0.5], [0.2, 0.9, 0.5]])
    mean, lo, hi = bootstrap_band(curves)
    assert np.allclose(mean, curves.mean(0))
    assert np.all(lo <= mean + 1e-12) and np.all(hi >= mean - 1e-12)
    assert lo[1] < hi[1] and lo[2] == hi[2] == 0.5   # equal seeds: no spread
    one = bootstrap_band(curves[:1])
    assert all(np.allclose(x, curves[0]) for x in one)


def test_every_line_of_a_figure_is_the_same_quantity(tmp_path):
    a = _run(tmp_path, "a", "avn", 0, [0.0, 0.2, 0.4, 0.6], evaluated=True)
    b = _run(tmp_path, "b", "avn", 1, [0.0, 0.4, 0.6, 0.8], evaluated=True)
    c = _run(tmp_path, "c", "saavn:PVC", 0, [0.1, 0.1, 0.3], evaluated=False)
    assert curve_quantity([a, b]) == "validation"
    assert curve_quantity([a, b, c]) == "training"   # one run lacks validation: training for every line
    [band] = variant_bands([a, b], "validation", "spl")
    assert band.seeds == 2 and band.steps[0] == 100 and band.steps[-1] == 400
    assert np.isclose(band.mean[-1], (0.3 + 0.4) / 2)   # validation rows (spl / 2 here), not the training curve
    bands = variant_bands([a, b, c], "training", "spl")
    assert [x.label for x in bands] == ["avn", "saavn:PVC"] and bands[1].steps[-1] == 300


def test_walls_stand_between_grid_neighbours_the_graph_does_not_connect():
    # three cells in a row, 1 m apart: 0-1 connected, 1-2 not (a wall), every outer side a wall
    xz = np.array([[0.5, 0.5], [1.5, 0.5], [2.5, 0.5]])
    assert grid_size_of({"grid_size": None}, xz) == 1.0
    segs = wall_segments(xz, [10, 11, 12], [[10, 11]], 1.0)
    inner = [s for s in segs if np.isclose(s[0][0], s[1][0]) and 0.9 < s[0][0] < 2.1]
    assert len(inner) == 1 and np.isclose(inner[0][0][0], 2.0)   # between cells 1 and 2 only
    assert len(segs) == 1 + 2 + 3 + 3   # that wall, the two ends, top and bottom of each cell


def _cell(sr: float, spl: float) -> dict:
    return {"success": {"mean": sr, "se": 0.01}, "spl": {"mean": spl, "se": 0.01}, "reward": {"mean": 1.0, "se": 0.1}}


def test_bench_cells_become_runs_with_one_split_and_the_random_row(tmp_path):
    """bench/claim.py's JSON drawn by saavn report's final-score plot: labels, envs and the baseline carried over."""
    from bench.report_figures import claim_runs, draw, title_for
    from services.app.report_plots import final_score_envs

    res = {"commit": "abc1234", "command": "python bench/claim.py --seeds 0 1", "episodes": 100, "eval_seeds": 2,
           "random": {"clean": _cell(0.3, 0.07), "PVC_random": _cell(0.3, 0.07)},
           "runs": {f"{v}-s{s}": {"variant": label, "seed": s, "steps": 1000, "dir": str(tmp_path / f"{v}{s}"),
                                  "cells": {"clean": _cell(0.9, 0.6 + s / 10), "PVC_random": _cell(0.1, 0.05),
                                            "PVC_learned@s0": _cell(0.1, 0.04), "seen_clean": _cell(1.0, 0.9)}}
                    for v, label in (("avn", "AVN"), ("pvc", "SAAVN:PVC")) for s in (0, 1)}}
    runs = claim_runs(res)
    assert [(r.variant, r.seed) for r in runs] == [("AVN", 0), ("AVN", 1), ("SAAVN:PVC", 0), ("SAAVN:PVC", 1)]
    assert runs[1].cells["clean"].metric("spl") == 0.7 and runs[0].cells["clean"].episodes == 200
    assert runs[0].random["clean"].metric("success") == 0.3 and not runs[1].random
    # per-attacker and seen-scene columns are other quantities: the figure keeps Table 2's envs only
    assert final_score_envs(runs) == ["clean", "PVC_random"]
    title = title_for(res, runs)
    assert "abc1234" in title and "200 episodes" in title
    made = draw(runs, tmp_path / "fig", title)
    assert [p.name for p in made] == ["final_scores.png"]   # no run directory left: no curves to draw
    assert (tmp_path / "fig" / "final_scores.pdf").is_file()


def test_redraw_of_a_file_that_is_no_bench_report_is_one_line(tmp_path, capsys):
    from bench.report_figures import main as redraw

    bad = tmp_path / "x.json"
    bad.write_text("[1, 2]")
    import sys
    argv, sys.argv = sys.argv, ["report_figures.py", str(bad)]
    try:
        assert redraw() == 2
    finally:
        sys.argv = argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a bench/claim.py or bench/learning.py report" in err[0]
