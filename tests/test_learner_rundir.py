"""A learner that starts a new life sets the previous life's `best.*` aside when it names a version this life
trains again (issue 22): after a kill -9 before a checkpoint, version numbers are reused for other weights."""

import json

from services.learner.rundir import set_aside_lost_best


def _best(out, version: int, epoch: int = 7) -> None:
    (out / "eval").mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    (out / "eval" / "best.json").write_text(json.dumps({"version": version, "epoch": epoch, "spl": 0.5}))
    (out / "checkpoints" / "best.pt").write_bytes(b"weights")


def test_a_fresh_life_without_a_checkpoint_sets_every_best_aside(tmp_path):
    _best(tmp_path, 12)
    moved = set_aside_lost_best(tmp_path, None)
    assert sorted(p.name for p in moved) == ["best.lost-e7.json", "best.lost-e7.pt"]
    assert not (tmp_path / "eval" / "best.json").exists() and not (tmp_path / "checkpoints" / "best.pt").exists()
    assert json.loads((tmp_path / "eval" / "best.lost-e7.json").read_text())["version"] == 12


def test_a_best_above_the_resumed_version_is_set_aside_one_at_or_below_is_kept(tmp_path):
    _best(tmp_path, 25)
    assert set_aside_lost_best(tmp_path, 20)                     # v25 of the lost stretch: v21.. are retrained
    _best(tmp_path, 15)
    assert set_aside_lost_best(tmp_path, 20) == []               # v15: the resumed v20 descends from it
    assert (tmp_path / "eval" / "best.json").is_file()


def test_no_best_nothing_to_do(tmp_path):
    assert set_aside_lost_best(tmp_path, None) == []
