"""bench/claim_cells.py: a committed `saavn eval` cell is found by what it measured (flags in any order, the
checkpoints' bytes), merged across per-env files, and never served for other checkpoints or flags."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.claim_cells import find_cell, flags_of, stamp_of, write_cell


def _result(*envs: str, spl: float = 0.5) -> dict:
    return {"checkpoint": "c.pt", "envs": [{"env": e, "policies": {"agent": {"metrics": {"spl": {"mean": spl}}}}}
                                           for e in envs]}


@pytest.fixture()
def ckpts(tmp_path: Path) -> tuple[Path, Path]:
    (tmp_path / "c.pt").write_bytes(b"agent weights")
    (tmp_path / "a.pt").write_bytes(b"attacker weights")
    return tmp_path / "c.pt", tmp_path / "a.pt"


def test_flags_ignore_order_and_split_out_the_envs():
    a = flags_of("saavn eval --checkpoint c.pt --envs clean,PVC_random --seeds 2 --json --split train_telephone")
    b = flags_of("saavn eval --split train_telephone --json --seeds 2 --checkpoint c.pt --envs clean,PVC_random")
    assert a == b
    assert a[1] == ["clean", "PVC_random"] and ("--json", "") in a[0] and ("--seeds", "2") in a[0]


def test_a_multi_env_request_is_merged_from_one_file_per_env(tmp_path, ckpts):
    stamp = stamp_of(*ckpts)
    write_cell(tmp_path / "cells" / "x-clean.json", "saavn eval --checkpoint c.pt --envs clean --json", stamp,
               _result("clean", spl=0.4))
    write_cell(tmp_path / "cells" / "x-pvc.json", "saavn eval --json --envs PVC_random --checkpoint c.pt", stamp,
               _result("PVC_random", spl=0.1))
    got = find_cell(tmp_path / "cells", "saavn eval --checkpoint c.pt --envs PVC_random,clean --json", stamp)
    assert [e["env"] for e in got["envs"]] == ["PVC_random", "clean"]
    assert got["envs"][1]["policies"]["agent"]["metrics"]["spl"]["mean"] == 0.4
    assert "command" not in got and "sha256" not in got
    on_disk = json.loads((tmp_path / "cells" / "x-clean.json").read_text())
    assert on_disk["command"].startswith("saavn eval") and on_disk["sha256"] == stamp


def test_other_weights_other_flags_or_a_missing_env_are_not_served(tmp_path, ckpts):
    ckpt, attacker = ckpts
    stamp = stamp_of(ckpt, attacker)
    cmd = "saavn eval --checkpoint c.pt --attacker-from a.pt --envs PVC_learned --json"
    write_cell(tmp_path / "cells" / "x.json", cmd, stamp, _result("PVC_learned"))
    assert find_cell(tmp_path / "cells", cmd, stamp) is not None
    attacker.write_bytes(b"retrained attacker")  # same path, other bytes: the cell no longer measures it
    assert find_cell(tmp_path / "cells", cmd, stamp_of(ckpt, attacker)) is None
    assert find_cell(tmp_path / "cells", cmd + " --split train_telephone", stamp) is None
    assert find_cell(tmp_path / "cells", cmd.replace("PVC_learned", "PVC_learned,clean"), stamp) is None
    assert find_cell(tmp_path / "nothing-here", cmd, stamp) is None


def test_a_cell_scored_on_a_tree_of_another_simulator_release_is_not_served(tmp_path, ckpts):
    stamp = stamp_of(*ckpts)
    cmd = "saavn eval --checkpoint c.pt --envs clean --json"
    now, other = {"pyroomacoustics": "0.10.1"}, {"pyroomacoustics": "0.11.0"}
    write_cell(tmp_path / "a" / "x.json", cmd, stamp, {**_result("clean"), "data_versions": other})
    assert find_cell(tmp_path / "a", cmd, stamp, now) is None and find_cell(tmp_path / "a", cmd, stamp, other)
    write_cell(tmp_path / "b" / "x.json", cmd, stamp, _result("clean"))  # from before cells recorded it
    assert find_cell(tmp_path / "b", cmd, stamp, now) is not None


def test_a_joined_run_trains_from_its_own_seeds_shipped_avn_agent(monkeypatch):
    """pvcjoin's training command starts each seed from <ship>/avn-s<seed>.pt (init_agent), not another seed's."""
    import sys

    import bench.claim as claim
    from bench.learning import train_cmd

    monkeypatch.setattr(sys, "argv", ["claim.py", "--preset", "heldout", "--ship", "ship/dir",
                                      "--learned-from", "pvcjoin"])
    args = claim.parse_args()
    assert args.learned_label == "SAAVN:PVC (attacker joins AVN's best)"
    for seed in (1, 2):
        cmd = train_cmd("pvcjoin", "sync", seed, 819_200, Path("runs/x"), Path("data/heldout"), "heldout")
        assert cmd[cmd.index("saavn:PVC") - 1] == "--variant"
        assert f"init_agent=ship/dir/avn-s{seed}.pt" in cmd
    assert not any("init_agent" in f for f in train_cmd("pvc", "sync", 1, 819_200, Path("r"), Path("d"), "heldout"))
    slow = train_cmd("pvcjoinlr", "sync", 2, 819_200, Path("runs/x"), Path("data/heldout"), "heldout")
    assert "init_agent=ship/dir/avn-s2.pt" in slow and "ppo.lr=2.5e-4" in slow  # the same join, the paper's rate
    assert not any("ppo.lr" in f for f in cmd)
    for other, variant in (("samdpjoinlr", "sa-mdp"), ("pv01joinlr", "saavn:P,V=0.1,C=person6"), ("avnjoinlr", "avn")):
        c = train_cmd(other, "sync", 2, 819_200, Path("runs/x"), Path("data/heldout"), "heldout")
        assert c[c.index(variant) - 1] == "--variant" and "init_agent=ship/dir/avn-s2.pt" in c and "ppo.lr=2.5e-4" in c


def _result_of(ckpt, envs: str, args, cache, attacker=None, baseline=False, split=None, seeds=None) -> dict:
    """saavn_eval's answer for a recorded call: one cell per env (SPL 0.5), the random row only with baseline."""
    pol = {"agent": {"metrics": {"spl": {"mean": 0.5, "se": 0.01}}}}
    if baseline:
        pol["random"] = pol["agent"]
    return {"envs": [{"env": e, "policies": pol} for e in envs.split(",")]}


@pytest.mark.parametrize("no_seen", [False, True])
def test_no_seen_leaves_out_only_the_seen_column(monkeypatch, tmp_path, no_seen):
    """--no-seen drops the training-house cells and nothing else: the random row still comes from --random-from,
    never from a --random-baseline flag that would change every first run's command (and miss its cached cell)."""
    import sys

    import bench.claim as claim

    calls: list[dict] = []
    monkeypatch.setattr(claim, "saavn_eval", lambda *a, **k: calls.append(k) or _result_of(*a, **k))
    monkeypatch.setattr(claim, "random_from", lambda spec: {"clean": {"spl": {"mean": 0.07, "se": 0.0}}})
    monkeypatch.setattr(sys, "argv", ["claim.py", "--preset", "heldout", "--out", str(tmp_path), "--cells",
                                      str(tmp_path / "cells"), "--random-from", "clean=r.json",
                                      *(["--no-seen"] if no_seen else [])])
    args = claim.parse_args()
    res = claim.evaluate(args, {("avn", 0): tmp_path / "avn-s0.pt", ("pvc", 0): tmp_path / "pvc-s0.pt"})
    assert not any(k.get("baseline") for k in calls)
    assert sum(k.get("split") == "train_telephone" for k in calls) == (0 if no_seen else 2)
    assert ("seen_clean" in res["runs"]["avn-s0"]["cells"]) is not no_seen
    assert "PVC_learned@s0" in res["runs"]["avn-s0"]["cells"] and res["random"]["clean"]["spl"]["mean"] == 0.07


def test_own_attacker_scores_each_run_only_against_its_own_seeds_attacker(monkeypatch, tmp_path):
    """--own-attacker: the diagonal of the attacker matrix, one PVC_learned call per run, from its own seed's run,
    cached under the same file name as the full matrix's cell (so committed cells are reused)."""
    import sys

    import bench.claim as claim

    calls: list[tuple] = []
    monkeypatch.setattr(claim, "saavn_eval", lambda *a, **k: calls.append((a, k)) or _result_of(*a, **k))
    monkeypatch.setattr(claim, "random_from", lambda spec: {"clean": {"spl": {"mean": 0.07, "se": 0.0}}})
    monkeypatch.setattr(sys, "argv", ["claim.py", "--preset", "heldout", "--out", str(tmp_path), "--cells",
                                      str(tmp_path / "cells"), "--random-from", "clean=r.json", "--no-seen",
                                      "--learned-from", "pvcjoinlr", "--own-attacker"])
    args = claim.parse_args()
    shipped = {(v, s): tmp_path / f"{v}-s{s}.pt" for v in ("avn", "pvcjoinlr") for s in (0, 1)}
    res = claim.evaluate(args, shipped)
    learned = [(a[0].name, k["attacker"].name, a[3].name) for a, k in calls if k.get("attacker") is not None]
    assert sorted(learned) == [("avn-s0.pt", "pvcjoinlr-s0.pt", "avn-s0-vs-pvcjoinlr-s0.json"),
                               ("avn-s1.pt", "pvcjoinlr-s1.pt", "avn-s1-vs-pvcjoinlr-s1.json"),
                               ("pvcjoinlr-s0.pt", "pvcjoinlr-s0.pt", "pvcjoinlr-s0-vs-pvcjoinlr-s0.json"),
                               ("pvcjoinlr-s1.pt", "pvcjoinlr-s1.pt", "pvcjoinlr-s1-vs-pvcjoinlr-s1.json")]
    for row in res["runs"].values():
        assert [k for k in row["cells"] if k.startswith("PVC_learned")] == ["PVC_learned@own"]


def test_the_joined_decoy_run_trains_like_pvcjoinlr_with_the_goal_sound_allowed(monkeypatch):
    import sys

    import bench.claim as claim
    from bench.learning import train_cmd

    monkeypatch.setattr(sys, "argv", ["claim.py", "--preset", "heldout", "--ship", "ship/dir"])
    claim.parse_args()
    c = train_cmd("pvcgoaljoinlr", "sync", 2, 819_200, Path("runs/x"), Path("data/heldout"), "heldout")
    assert c[c.index("saavn:PVC") - 1] == "--variant"
    assert {"init_agent=ship/dir/avn-s2.pt", "ppo.lr=2.5e-4", "env.attacker.cat_pool=heard+goal",
            "env.attacker.cat_head=heard+goal"} <= set(c)


def test_every_run_faces_the_joined_decoy_attacker_in_its_own_column(monkeypatch, tmp_path):
    """A shipped pvcgoaljoinlr run's attacker scores every run (itself too) in a PVCgoal_learned column of its own,
    and is never averaged into PVC_learned (those are the --learned-from variant's attackers)."""
    import sys

    import bench.claim as claim

    calls: list[tuple] = []
    monkeypatch.setattr(claim, "saavn_eval", lambda *a, **k: calls.append((a, k)) or _result_of(*a, **k))
    monkeypatch.setattr(claim, "random_from", lambda spec: {"clean": {"spl": {"mean": 0.07, "se": 0.0}}})
    monkeypatch.setattr(sys, "argv", ["claim.py", "--preset", "heldout", "--out", str(tmp_path), "--cells",
                                      str(tmp_path / "cells"), "--random-from", "clean=r.json", "--no-seen",
                                      "--learned-from", "pvcjoinlr"])
    args = claim.parse_args()
    shipped = {(v, 2): tmp_path / f"{v}-s2.pt" for v in ("avn", "pvcjoinlr", "pvcgoaljoinlr")}
    res = claim.evaluate(args, shipped)
    decoy = sorted(a[3].name for a, k in calls if k.get("attacker") == tmp_path / "pvcgoaljoinlr-s2.pt")
    assert decoy == [f"{v}-s2-vs-goal-pvcgoaljoinlr-s2.json" for v in ("avn", "pvcgoaljoinlr", "pvcjoinlr")]
    for row in res["runs"].values():
        assert sorted(k for k in row["cells"] if "learned@" in k) == ["PVC_learned@pvcjoinlr-s2",
                                                                       "PVCgoal_learned@pvcgoaljoinlr-s2"]
