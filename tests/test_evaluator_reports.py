"""The evaluator's writers on hand-made results: Table 2 markdown, results.jsonl/csv (atomic, reloadable), the
learning-curve PNG, and the evaluation-env names -> attacker head modes."""

from __future__ import annotations

import csv
import json
import math

import pytest

from saavn_common.env.config import EnvConfig
from saavn_common.env.metrics import aggregate
from saavn_common.errors import ConfigError
from saavn_common.rl.variants import parse_variant
from saavn_common.evaluation import envs as envmod
from services.evaluator.plot import plot_learning_curve
from saavn_common.evaluation.results import ResultRow, ResultsStore
from saavn_common.evaluation.table import render_report, render_table

PNG = b"\x89PNG\r\n\x1a\n"


def row(version: int, env: str, spl: float, r: float, split: str = "val_telephone", steps: int = -1,
        n: int = 4) -> ResultRow:
    eps = [{"spl": spl + d, "sspl": spl, "success": 1.0 if spl + d > 0 else 0.0, "reward": r + 10 * d, "dtg": 1.0,
            "ndtg": 0.1, "length": 20, "collisions": 0} for d in (-0.05, 0.05, -0.05, 0.05)[:n]]
    return ResultRow.from_aggregate(aggregate(eps), run_id="r1", policy_version=version, split=split, env=env,
                                    variant="saavn:PVC", steps=steps if steps >= 0 else 1000 * version)


def test_rows_carry_mean_and_standard_error_of_aggregate():
    r = row(3, "clean", 0.5, 10.0)
    assert r.episodes == 4
    assert r.metric("spl") == pytest.approx(0.5)
    assert r.metric("spl_se") == pytest.approx(math.sqrt(4 * 0.05**2 / 3) / 2)  # sample std / sqrt(n)
    assert r.metric("r_mean") == pytest.approx(10.0) and r.metric("r_mean_se") > 0
    assert "reward" not in r.metrics  # the paper's R_mean name is used


def test_table_has_policy_rows_env_columns_and_spl_rmean_cells():
    rows = [row(v, e, 0.1 * v + i / 100, -2.0 + v, steps=500 * v)
            for v in (2, 4) for i, e in enumerate(["learned", "clean", "P_random"])]
    text = render_table(rows, "val_telephone")
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == ["policy", "steps", "clean", "P_random", "learned"]  # paper column order, not arrival order
    body = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
    assert [b[0] for b in body] == ["saavn:PVC @ v2", "saavn:PVC @ v4"]
    assert body[1][1] == "2000"
    assert body[1][2] == "0.410±0.029 / 2.0±0.3"  # clean at v4: SPL 0.41, R_mean 2.0 (s.e. of ±0.05 / ±0.5)


def test_table_keeps_the_newest_rows_and_marks_missing_cells():
    rows = [row(v, "clean", 0.2, 1.0) for v in range(1, 6)] + [row(5, "PVC_random", 0.1, 0.5)]
    text = render_table(rows, "val_telephone", max_rows=2)
    assert "@ v3" not in text and "@ v4" in text and "@ v5" in text
    assert "3 older versions" in text
    v4 = next(ln for ln in text.splitlines() if "@ v4" in ln)
    assert v4.rstrip(" |").endswith("–")  # v4 was not evaluated in PVC_random


def test_report_labels_the_learned_column_with_the_variant_heads():
    rows = [row(1, "learned", 0.3, 1.0), row(1, "clean", 0.3, 1.0, split="test_telephone")]
    text = render_report(rows, variant=parse_variant("saavn:P,V=0.1,C=person6"))
    assert "learned P" in text and "**val_telephone**" in text and "**test_telephone**" in text


def test_results_store_writes_jsonl_and_csv_atomically_and_reloads(tmp_path):
    store = ResultsStore(tmp_path / "eval")
    store.add([row(1, "clean", 0.2, 1.0), row(1, "P_fix", 0.1, 0.0)])
    store.add([row(2, "clean", 0.3, 2.0)])
    assert not [p for p in (tmp_path / "eval").iterdir() if p.name.startswith(".")]  # no temp files left
    lines = (tmp_path / "eval" / "results.jsonl").read_text().splitlines()
    assert [json.loads(ln)["env"] for ln in lines] == ["clean", "P_fix", "clean"]
    with open(tmp_path / "eval" / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 3 and table[2]["policy_version"] == "2" and float(table[2]["spl"]) == pytest.approx(0.3)
    assert float(table[0]["r_mean_se"]) > 0 and table[0]["variant"] == "saavn:PVC"
    again = ResultsStore(tmp_path / "eval")  # a restarted evaluator continues from the file
    assert [(r.policy_version, r.env) for r in again.rows] == [(1, "clean"), (1, "P_fix"), (2, "clean")]
    assert again.evaluated("val_telephone") == {1, 2}


def test_results_store_skips_a_corrupt_line_and_writes_nan_as_null(tmp_path):
    d = tmp_path / "eval"
    store = ResultsStore(d)
    bad = row(1, "clean", 0.2, 1.0)
    bad.metrics["spl"] = float("nan")
    store.add([bad])
    assert json.loads((d / "results.jsonl").read_text())["metrics"]["spl"] is None
    with open(d / "results.jsonl", "a") as fh:
        fh.write("{not json\n")
    again = ResultsStore(d)
    assert len(again.rows) == 1 and math.isnan(again.rows[0].metric("spl"))


def test_learning_curve_png_per_env(tmp_path):
    rows = [row(v, e, 0.1 * v, v) for v in (1, 2, 3) for e in ("clean", "PVC_random")]
    out = plot_learning_curve(rows, tmp_path / "eval" / "learning_curve.png", "val_telephone")
    assert out is not None and out.read_bytes()[:8] == PNG and out.stat().st_size > 5000
    assert plot_learning_curve(rows, tmp_path / "none.png", "test_telephone") is None


def test_env_names_map_to_the_paper_attacker_settings():
    base = EnvConfig()
    pvc = parse_variant("saavn:PVC")
    names = envmod.parse_env_names(",".join(envmod.DEFAULT_ENVS))
    by = {e.name: e for e in envmod.resolve(names, base, pvc, 1)}
    assert by["clean"].cfg.num_attackers == 0
    heads = {n: (e.cfg.attacker.pos, e.cfg.attacker.vol, e.cfg.attacker.cat) for n, e in by.items() if n != "clean"}
    assert heads["P_fix"] == ("fix", "fix", "fix")
    assert heads["P_random"] == ("random", "fix", "fix")
    assert heads["V_random"] == ("fix", "random", "fix")
    assert heads["C_random"] == ("fix", "fix", "random")
    assert heads["PVC_random"] == ("random", "random", "random")
    assert heads["learned"] == ("learned", "learned", "learned") and by["learned"].uses_attacker_net
    assert all(e.cfg.episode_order == "sequential" for e in by.values())
    # the fixed values are the protocol's (V = 0.1, C = person6), not the variant's; 'learned' needs learned heads
    p = parse_variant("saavn:P,V=0.3,C=birds")
    fix = envmod.env_config("P_fix", base, p, 2)
    assert fix.num_attackers == 2 and fix.attacker.vol_fix == 0.1 and fix.attacker.cat_fix == "person6"
    assert envmod.env_config("learned", base, p, 1).attacker.vol_fix == 0.3  # legacy 'learned': as trained
    assert envmod.env_config("learned", base, parse_variant("avn"), 1) is None
    assert [e.name for e in envmod.resolve(["clean", "learned"], base, parse_variant("avn"), 1)] == ["clean"]


@pytest.mark.parametrize("bad", ["", "dirty", "Q_random", "PP_fix", "P_sometimes"])
def test_bad_env_names_are_one_line_config_errors(bad):
    with pytest.raises(ConfigError, match="--envs"):
        envmod.parse_env_names(bad)


def test_random_baseline_row_stays_on_top_and_is_drawn_as_a_reference(tmp_path):
    import dataclasses

    from saavn_common.evaluation.results import BASELINE, BASELINE_VERSION

    rows = [row(v, "clean", 0.1 * v, float(v)) for v in range(1, 6)]
    base = dataclasses.replace(row(0, "clean", 0.15, 6.5), variant=BASELINE, policy_version=BASELINE_VERSION,
                               steps=-1)
    text = render_table(rows + [base], "val_telephone", max_rows=2)
    body = [ln for ln in text.splitlines() if ln.startswith("| ")][1:]
    assert body[0].startswith("| random (baseline) | – | 0.150±0.029 / 6.5")
    assert [b.split("|")[1].strip() for b in body[1:]] == ["saavn:PVC @ v4", "saavn:PVC @ v5"]
    assert "perfect stopping" in text
    store = ResultsStore(tmp_path / "eval")
    store.add(rows + [base])
    assert store.has_baseline("val_telephone", "clean") and not store.has_baseline("val_telephone", "P_random")
    assert BASELINE_VERSION not in store.evaluated("val_telephone")  # the schedule ignores the reference row
    out = plot_learning_curve(store.rows, tmp_path / "curve.png", "val_telephone")
    assert out is not None and out.read_bytes()[:8] == PNG


def test_results_are_appended_not_rewritten(tmp_path):
    """A week-long run appends each result (the files are never rewritten whole per result) and a restarted
    evaluator continues the same files."""
    from saavn_common.evaluation.results import ResultRow, ResultsStore

    def row(v: int, **extra) -> ResultRow:
        return ResultRow(time=float(v), run_id="r", variant="avn", policy_version=v, steps=v * 10, split="val",
                         env="clean", episodes=4, duration_s=0.1, metrics={"spl": 0.5, "spl_se": 0.1, **extra})

    st = ResultsStore(tmp_path)
    st.add([row(1)])
    ino = (tmp_path / "results.jsonl").stat().st_ino, (tmp_path / "results.csv").stat().st_ino
    st.add([row(2)])
    assert ((tmp_path / "results.jsonl").stat().st_ino, (tmp_path / "results.csv").stat().st_ino) == ino
    again = ResultsStore(tmp_path)
    again.add([row(3)])
    assert [r.policy_version for r in ResultsStore(tmp_path).rows] == [1, 2, 3]
    lines = (tmp_path / "results.csv").read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("time,run_id")
    again.add([row(4, new_metric=1.0)])  # a new column: the CSV is rewritten once with it
    assert "new_metric" in (tmp_path / "results.csv").read_text().splitlines()[0]
