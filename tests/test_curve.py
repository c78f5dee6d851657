"""The learning curve is appended row by row, stays out of the checkpoint, and a resume keeps the rows up to the
checkpoint's update (a killed run may have appended past it)."""

from __future__ import annotations

import json

from saavn_common.rl.curve import CURVE_FILE, Curve, read_curve


def test_rows_are_appended_and_a_resume_cuts_those_past_the_checkpoint(tmp_path):
    c = Curve(tmp_path, "t")
    c.start(None)
    for u in range(1, 6):
        c.append({"update": u, "step": 64 * u, "r_mean": float(u), "success": 0.5, "spl": 0.25})
    ino = (tmp_path / CURVE_FILE).stat().st_ino
    c.append({"update": 6, "step": 384, "r_mean": 6.0, "success": 0.5, "spl": 0.25})
    assert (tmp_path / CURVE_FILE).stat().st_ino == ino            # appended, not rewritten
    with open(tmp_path / CURVE_FILE, "a") as fh:
        fh.write('{"update": 7, "st')                                 # the torn line of a killed writer
    assert [r["update"] for r in read_curve(tmp_path)] == [1, 2, 3, 4, 5, 6]
    again = Curve(tmp_path, "t")
    again.start(4)                                                   # checkpoint at update 4
    assert [r["update"] for r in again.rows] == [1, 2, 3, 4] == [r["update"] for r in read_curve(tmp_path)]
    again.plot()
    assert (tmp_path / "learning_curve.png").stat().st_size > 0


def test_a_run_from_before_curve_jsonl_resumes_from_its_checkpoint_rows(tmp_path):
    legacy = [{"update": u, "step": u, "return": 0.0, "success": 0.0, "spl": 0.0} for u in (1, 2, 3)]
    (tmp_path / "curve.json").write_text(json.dumps(legacy))
    # rows of before the rename carry the mean return as "return": read back under its one name, r_mean
    assert read_curve(tmp_path) == [{"update": u, "step": u, "r_mean": 0.0, "success": 0.0, "spl": 0.0}
                                    for u in (1, 2, 3)]
    c = Curve(tmp_path, "t")
    c.start(2, legacy_rows=None)
    assert [r["update"] for r in c.rows] == [1, 2]
    assert [r["update"] for r in read_curve(tmp_path)] == [1, 2]    # now from curve.jsonl
