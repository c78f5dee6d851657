import pytest

from saavn_common.errors import ConfigError
from saavn_common.rl.variants import parse_variant


def test_agent_only_variants_train_in_the_clean_env():
    for name in ("avn", "sa-mdp", "random"):
        v = parse_variant(name)
        assert not v.has_attacker and v.env_config().num_attackers == 0
    assert not parse_variant("random").trains and parse_variant("avn").trains


def test_saavn_single_head_fixes_the_others():
    v = parse_variant("saavn:P")
    assert v.heads == {"pos": "learned", "vol": "fix", "cat": "fix"} and v.learned_heads == ("pos",)
    env = v.env_config(num_attackers=1)
    assert env.num_attackers == 1 and env.attacker.pos == "learned" and env.attacker.vol == "fix"


def test_saavn_pvc_and_fixed_values():
    assert parse_variant("saavn:PVC").learned_heads == ("pos", "vol", "cat")
    v = parse_variant("saavn:P,V=0.1,C=person6")
    att = v.attacker_config()
    assert (att.pos, att.vol, att.cat, att.vol_fix, att.cat_fix) == ("learned", "fix", "fix", 0.1, "person6")
    r = parse_variant("saavn:C,P=random,V=random").attacker_config()
    assert (r.pos, r.vol, r.cat) == ("random", "random", "learned")


def test_idl_defaults_to_all_heads_with_independent_learners():
    v = parse_variant("idl")
    assert v.learner_mode == "idl" and v.learned_heads == ("pos", "vol", "cat")
    assert parse_variant("idl:V").learned_heads == ("vol",)
    assert parse_variant("saavn:PVC").learner_mode == "joint"


@pytest.mark.parametrize("bad", ["saavn", "saavn:", "saavn:X", "saavn:V=2", "saavn:P=0.3", "saavn:V=0.1", "ppo"])
def test_malformed_variants_raise_one_line_config_errors(bad):
    with pytest.raises(ConfigError) as exc:
        parse_variant(bad)
    assert "\n" not in str(exc.value)
