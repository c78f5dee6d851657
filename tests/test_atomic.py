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


def test_kept_checkpoints_survive_the_next_write_and_are_bounded(tmp_path):
    from saavn_common.rl.checkpoint import keep_checkpoint

    for v in range(1, 6):
        atomic_write_text(tmp_path / "checkpoint.pt", f"v{v}")        # replaced atomically, like the learner's
        keep_checkpoint(tmp_path, v * 100, keep_max=3)
    kept = sorted((tmp_path / "checkpoints").iterdir(), key=lambda p: int(p.stem[1:]))
    assert [p.name for p in kept] == ["v300.pt", "v400.pt", "v500.pt"]
    assert [p.read_text() for p in kept] == ["v3", "v4", "v5"]          # each the checkpoint of its version
