"""The held-out-scene benchmark's split properties: scenes disjoint between train / val / test, evaluation episodes
never repeated, and `saavn data check` saying so (and failing a tree that breaks them)."""

from __future__ import annotations

import gzip
import json

import pytest

from saavn_common.data import SoundSpacesData
from saavn_common.data.check import check_tree, split_properties
from saavn_common.data.generate.make import make_dataset, scene_assignment
from saavn_common.data.generate.presets import get_preset
from saavn_common.data.generate.shards import select_scenes
from saavn_common.errors import UserError

HELDOUT = get_preset("heldout")
# the heldout preset's houses and split rules, 5 scenes (3/1/1) and small renders: seconds on one core
SMALL = HELDOUT.with_(num_scenes=5, scene_splits=(3, 1, 1), obs_size=16,
                      episodes={"train_telephone": 30, "val_telephone": 20, "test_telephone": 40,
                                "train_multiple": 30, "val_multiple": 20, "test_multiple_unheard": 40})


def test_heldout_preset_splits_scenes_like_soundspaces_with_enough_test_and_val_episodes():
    a, b, c = HELDOUT.scene_splits
    assert a + b + c == HELDOUT.num_scenes >= 20
    assert (round(a / HELDOUT.num_scenes, 2), round(b / HELDOUT.num_scenes, 2), round(c / HELDOUT.num_scenes, 2)) \
        == (0.58, 0.17, 0.25)
    assert HELDOUT.episodes["test_telephone"] * c >= 1000 and HELDOUT.episodes["val_telephone"] * b >= 200
    assign = scene_assignment(HELDOUT)
    assert not set(assign["train"]) & set(assign["val"]) and not set(assign["train"]) & set(assign["test"])
    assert not set(assign["val"]) & set(assign["test"])


@pytest.fixture(scope="module")
def small_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout-small")
    make_dataset(SMALL, root, seed=0, rirs="lazy", progress=False, workers=1)
    return root


def test_data_check_states_disjoint_scenes_and_distinct_evaluation_episodes(small_tree):
    rep = check_tree(small_tree, "mp3d", rir_sample=0)
    assert rep.problems == []
    assert rep.summary["split_scenes"] == "train 3 / val 1 / test 1"
    assert rep.summary["scene_disjoint"] == "yes"
    props = split_properties(SoundSpacesData(small_tree, "mp3d"))
    for split in ("val_telephone", "test_telephone", "test_multiple_unheard"):
        d = props["splits"][split]
        assert d["repeats"] == 0 and d["distinct"] == d["episodes"] == SMALL.episodes[split]


def test_data_check_fails_a_held_out_tree_whose_test_split_repeats_an_episode_or_shares_a_scene(small_tree, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(small_tree, bad, symlinks=True)
    content = bad / "datasets" / "mp3d" / "v1" / "test_telephone" / "content"
    f = next(content.glob("*.json.gz"))
    eps = json.loads(gzip.decompress(f.read_bytes()))["episodes"]
    f.write_bytes(gzip.compress(json.dumps({"episodes": eps + [dict(eps[0], episode_id="dup")]}).encode()))
    train_scene = scene_assignment(SMALL)["train"][0]
    g = bad / "datasets" / "mp3d" / "v1" / "val_telephone" / "content"
    src = bad / "datasets" / "mp3d" / "v1" / "train_telephone" / "content" / f"{train_scene}.json.gz"
    shutil.copy(src, g / src.name)
    rep = check_tree(bad, "mp3d", rir_sample=0)
    text = "\n".join(rep.problems)
    assert "1 repeated (scene, start, goal) episodes in an evaluation split" in text
    assert "train/val splits share scenes" in text and train_scene in text
    assert rep.summary["scene_disjoint"].startswith("no")


def test_rir_fill_selects_a_split_kinds_scenes_or_named_scenes():
    dsm = {"scenes": ["a", "b", "c"], "scene_splits": {"train": ["a"], "val": ["b"], "test": ["c"]}}
    assert select_scenes(dsm, None) == ["a", "b", "c"]
    assert select_scenes(dsm, "test") == ["c"]
    assert select_scenes(dsm, "a,c") == ["a", "c"]
    with pytest.raises(UserError, match="--scenes: x not in this tree"):
        select_scenes(dsm, "a,x")


def test_results_say_whether_their_episodes_play_in_training_houses(small_tree):
    from saavn_common.data.check import scene_relation, scenes_sentence

    data = SoundSpacesData(small_tree, "mp3d")
    test = scene_relation(data, "train_telephone", "test_telephone")
    assert (test["kind"], test["houses"], test["trained_in"]) == ("unseen", 1, 0)
    assert scenes_sentence(test).startswith("scenes: UNSEEN — test_telephone plays 1 house(s), none of them")
    seen = scene_relation(data, "train_telephone", "train_telephone")
    assert (seen["kind"], seen["houses"], seen["trained_in"]) == ("seen", 3, 3)
    assert "not generalisation" in scenes_sentence(seen)
    assert scene_relation(data, "no_such_split", "test_telephone")["kind"] == "unknown"
