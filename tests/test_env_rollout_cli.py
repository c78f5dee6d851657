"""``saavn env rollout`` on a hand-written SoundSpaces tree: clean and attacked, table and JSON, bad input."""

import json

import pytest

from handmade_tree import write_tree
from services.app.cli import main


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("tree")
    write_tree(root, "mp3d")
    return root


def _run(capsys, root, *extra):
    rc = main(["env", "rollout", "--data-root", str(root), "--dataset", "mp3d", "--split", "test_telephone",
               "--episodes", "4", "--policy", "random", *extra])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_rollout_prints_the_six_metrics_clean_and_attacked(tree, capsys):
    rc, out, _ = _run(capsys, tree)
    assert rc == 0
    for label in ("SPL", "SSPL", "SR", "R_mean", "DTG", "NDTG"):
        assert label in out
    rc, out, _ = _run(capsys, tree, "--attacker", "pos=random,vol=random,cat=random", "--json", "--seed", "3",
                      "--num-envs", "2")
    assert rc == 0
    res = json.loads(out)
    assert res["episodes"] == 4 and res["num_attackers"] == 1
    for label in ("SPL", "SSPL", "SR", "R_mean", "DTG", "NDTG"):
        assert isinstance(res[label], float)
    assert 0.0 <= res["SPL"] <= res["SR"] <= 1.0   # perfect stopping makes SR the fraction that found the goal


def test_rollout_is_reproducible(tree, capsys):
    a = json.loads(_run(capsys, tree, "--json", "--seed", "7")[1])
    b = json.loads(_run(capsys, tree, "--json", "--seed", "7")[1])
    assert a == b


@pytest.mark.parametrize("extra,msg", [
    (["--attacker", "pos=learned"], "learned"),
    (["--attacker", "pos=sideways"], "pos"),
    (["--set", "max_steps=0"], "max_steps"),
    (["--split", "nope"], "split"),
])
def test_rollout_bad_input_is_one_line_exit_2(tree, capsys, extra, msg):
    rc, _, err = _run(capsys, tree, *extra)
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1
