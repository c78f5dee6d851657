"""The learner's run configuration crosses the wire intact and refuses what is not a ClusterConfig."""

import json

import pytest

from saavn_common.bus import wire
from saavn_common.config import to_dict
from saavn_common.errors import ConfigError
from saavn_common.run_config import build_cluster_config, config_from_json


def test_cluster_config_round_trips_through_a_run_config_message():
    cfg = build_cluster_config("tiny", "saavn:P,V=0.3", 5000, ["dist.max_policy_lag=3", "ppo.lr=5e-4"], seed=4)
    msg = wire.RunConfig(run_id="r1", config=json.dumps(to_dict(cfg)))
    got = wire.decode(msg.encode(), wire.RunConfig, run_id="r1")
    back = config_from_json(got.config)
    assert back == cfg and back.dist.max_policy_lag == 3 and back.ppo.lr == 5e-4 and back.model.hidden_size == 64


@pytest.mark.parametrize("text,reason", [("not json", "bad_field"), ("[1, 2]", "bad_field"),
                                         ("x" * (wire.MAX_CONFIG + 1), "bad_field")])
def test_bad_run_config_payloads_raise_wire_errors(text, reason):
    with pytest.raises(wire.WireError) as e:
        wire.decode(wire.RunConfig(run_id="r1", config=text).encode(), wire.RunConfig)
    assert e.value.reason == reason


def test_unknown_config_keys_are_refused_in_one_line():
    with pytest.raises(ConfigError, match="dist"):
        config_from_json(json.dumps({"dist": {"chunks_per_updat": 2}}))
    with pytest.raises(ConfigError):
        build_cluster_config("tiny", "saavn:PVC", 100, ["dist.stale_chunks=maybe"])


def test_workers_split_the_run_envs_so_an_update_matches_the_local_batch():
    from saavn_common.run_config import build_cluster_config

    cfg = build_cluster_config("tiny", "avn", 1000, ["dist.chunks_per_update=2"])
    assert cfg.num_envs == 8 and cfg.worker_envs() == 4   # 2 chunks x 4 envs x T = the local 8 x T batch
    assert build_cluster_config("tiny", "avn", 1000, ["dist.chunks_per_update=16"]).worker_envs() == 1
    assert build_cluster_config("tiny", "avn", 1000, ["dist.envs_per_worker=6"]).worker_envs() == 6
