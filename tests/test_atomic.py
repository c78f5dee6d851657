"""Temp files of a writer killed mid-write are cleaned at the next start, and only those."""

from __future__ import annotations

from saavn_common.atomic import atomic_write_text, remove_stale_temps


def test_stale_temps_of_named_files_are_removed_and_nothing_else(tmp_path):
    atomic_write_text(tmp_path / "checkpoint.pt", "x")
    (tmp_path / ".checkpoint.pt.abc123.tmp").write_text("partial")   # what a kill -9 mid-write leaves
    (tmp_path / ".curve.json.q1.tmp").write_text("partial")
    (tmp_path / ".other.bin.zz.tmp").write_text("not ours")
    assert remove_stale_temps(tmp_path, ("checkpoint.pt", "curve.json")) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.bin.zz.tmp", "checkpoint.pt"]
    assert (tmp_path / "checkpoint.pt").read_text() == "x"
