"""The evaluation protocol (evaluation/envs.py): run-independent environments, the paper's fixed values, the fixed
position head's behaviour and the per-env overrides."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from saavn_common.env.config import AttackerConfig, EnvConfig
from saavn_common.env.vector import VectorEnv
from saavn_common.errors import ConfigError
from saavn_common.evaluation import envs as envmod
from saavn_common.rl.variants import parse_variant

from env_world import source

VARIANTS = ["avn", "sa-mdp", "idl", "saavn:PVC", "saavn:P", "saavn:P,V=0.3,C=birds", "saavn:C,V=0.9"]


def _run_env(i: int) -> EnvConfig:
    """Run env configs that differ in every attacker field a run may set (they must not reach the protocol)."""
    att = [AttackerConfig(), AttackerConfig(vol_fix=0.7, cat_fix="birds", vol_motion="sliding", cat_pool="heard",
                                            pos_fix_action=2, unheard=["fan"]),
           AttackerConfig(pos="learned", vol="fix", cat="random", vol_fix=0.3)][i % 3]
    return EnvConfig(max_steps=40, num_attackers=2, attacker=att)


def test_protocol_envs_are_identical_across_variants():
    fixed_random = [n for n in envmod.PROTOCOL_ENVS if not n.endswith("_learned")]
    learned = [n for n in envmod.PROTOCOL_ENVS if n.endswith("_learned")]
    seen: dict[str, list[EnvConfig]] = {}
    for i, name in enumerate(VARIANTS):
        v = parse_variant(name)
        for env in envmod.resolve(list(envmod.PROTOCOL_ENVS), _run_env(i), v, 1):
            seen.setdefault(env.name, []).append(env.cfg)
    for n in fixed_random:
        assert len(seen[n]) == len(VARIANTS) and all(c == seen[n][0] for c in seen[n]), n
    for n in learned:  # only variants that learned the heads get the env, and then the same one
        assert all(c == seen[n][0] for c in seen[n]), n
    assert len(seen["PVC_learned"]) == 2 and len(seen["P_learned"]) == 4  # idl, saavn:PVC, both saavn:P
    att = seen["P_fix"][0].attacker
    assert (att.pos, att.vol, att.cat, att.vol_fix, att.cat_fix, att.pos_fix_action) == \
        ("fix", "fix", "fix", 0.1, "person6", 0)
    assert (att.vol_motion, att.cat_pool, att.unheard) == ("skipping", "heard", [])
    assert seen["P_fix"][0].max_steps == 40 and seen["clean"][0].num_attackers == 0  # rewards/limits: the run's


def test_each_table2_column_is_realised_as_documented():
    base, v = EnvConfig(), parse_variant("saavn:PVC")
    by = {e.name: e for e in envmod.resolve(list(envmod.PROTOCOL_ENVS), base, v, 1)}
    modes = {n: (e.cfg.attacker.pos, e.cfg.attacker.vol, e.cfg.attacker.cat) for n, e in by.items() if n != "clean"}
    assert modes["P_random"] == ("random", "fix", "fix") and modes["P_learned"] == ("learned", "fix", "fix")
    assert modes["V_random"] == ("fix", "random", "fix") and modes["V_learned"] == ("fix", "learned", "fix")
    assert modes["C_random"] == ("fix", "fix", "random") and modes["C_learned"] == ("fix", "fix", "learned")
    assert modes["PVC_random"] == ("random",) * 3 and modes["PVC_learned"] == ("learned",) * 3
    # the four fixed columns: every head fixed (notation (2)-(3)) -> one environment, played once by saavn eval
    keys = {envmod.env_key(by[n]) for n in ("P_fix", "V_fix", "C_fix", "PVC_fix")}
    assert len(keys) == 1 and modes["PVC_fix"] == ("fix",) * 3
    assert envmod.env_key(by["P_random"]) != envmod.env_key(by["P_fix"])
    assert all(by[n].uses_attacker_net for n in by if n.endswith("learned"))
    assert not any(by[n].uses_attacker_net for n in by if not n.endswith("learned"))
    assert by["V_learned"].description == "P fix (stay after a random start), V learned, C=person6"
    # a variant without the heads: its X_learned envs do not apply (skipped by the service, an error in saavn eval)
    assert [e.name for e in envmod.resolve(["P_learned", "C_learned"], base, parse_variant("saavn:C"), 1)] == \
        ["C_learned"]


def test_per_env_overrides_and_bracket_aware_lists():
    names = envmod.parse_env_names("clean,P_learned[V=0.9,C=birds],C_random[pool=unheard],PVC_fix[P=forward]")
    assert names == ["clean", "P_learned[V=0.9,C=birds]", "C_random[pool=unheard]", "PVC_fix[P=forward]"]
    v = parse_variant("saavn:P")
    sweep = envmod.env_config("P_learned[V=0.9,C=birds]", EnvConfig(), v, 1)
    assert (sweep.attacker.pos, sweep.attacker.vol_fix, sweep.attacker.cat_fix) == ("learned", 0.9, "birds")
    assert envmod.env_config("C_random[pool=unheard]", EnvConfig(), v, 1).attacker.cat_pool == "unheard"
    assert envmod.env_config("PVC_fix[P=forward]", EnvConfig(), v, 1).attacker.pos_fix_action == 1
    for bad in ("P_fix[V=2]", "P_fix[Q=1]", "P_fix[V]", "P_sometimes", "PP_learned", "P_learned[pool=some]"):
        with pytest.raises(ConfigError, match="--envs"):
            envmod.parse_env_names(bad)


def test_person6_falls_back_to_the_banks_first_person_voice():
    class Bank:
        names = ["birds", "person1", "person2", "telephone"]
        person = ["person1", "person2"]

    cfg, text = envmod.protocol_env("C_fix", EnvConfig(), 1, sounds=Bank())
    assert cfg.attacker.cat_fix == "person1" and "C=person1" in text
    assert envmod.protocol_env("C_fix[C=birds]", EnvConfig(), 1, sounds=Bank())[0].attacker.cat_fix == "birds"


def test_fixed_position_is_a_constant_action_after_a_random_start():
    """P_fix: each episode starts the attacker at a random node and heading; it then stays there (action 0)."""
    def eps(scene):
        from env_world import episode
        return [episode(scene, 0, 0, 15, eid=str(i)) for i in range(6)]

    cfg, _ = envmod.protocol_env("P_fix", EnvConfig(max_steps=5), 1)
    venv = VectorEnv(source(eps, rows=4, cols=4), None, 2, cfg, seed=0)
    venv.reset()
    starts, inside = [], []
    for _ in range(30):
        before = venv.attacker_state()[:, 0, :2].copy()
        _, _, done, info = venv.step(np.zeros(2, np.int64), None)
        after = venv.attacker_state()[:, 0, :2]
        for k in range(2):
            if done[k]:
                starts.append(tuple(after[k]))
            else:
                inside.append(bool((before[k] == after[k]).all()))
        assert (info["attacker_applied"][:, 0, 0] == 0).all()
    venv.close()
    assert all(inside) and len(set(starts)) > 1  # constant within an episode, random start across episodes


def test_seen_columns_draw_categories_from_the_training_pool_and_unseen_ones_from_the_held_out_sounds():
    v = parse_variant("saavn:PVC")
    base = EnvConfig(attacker=AttackerConfig(pos="learned", vol="learned", cat="learned"))
    by = {e.name: e for e in envmod.resolve(["C_random", "PVC_learned", "PVC_learned[unseen]", "C_fix[unseen]"],
                                            base, v, 1)}
    assert by["C_random"].cfg.attacker.cat_pool == "heard"        # no goal sound, no held-out sound
    assert by["PVC_learned"].cfg.attacker.cat == "learned"
    unseen = by["PVC_learned[unseen]"]
    assert (unseen.cfg.attacker.pos, unseen.cfg.attacker.vol) == ("learned", "learned")
    assert (unseen.cfg.attacker.cat, unseen.cfg.attacker.cat_pool) == ("random", "unheard")
    assert unseen.uses_attacker_net and "C random unseen" in unseen.description
    assert by["C_fix[unseen]"].cfg.attacker.cat == "random"
    with pytest.raises(ConfigError, match="unknown setting 'unseen=1'"):
        envmod.resolve(["PVC_learned[unseen=1]"], base, v, 1)
