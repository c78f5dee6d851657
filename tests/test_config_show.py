"""`saavn config show` prints every --set key of the resolved config with its value and docstring (issue 21)."""

from __future__ import annotations

import dataclasses

from saavn_common import config as cfgmod
from saavn_common.run_config import ClusterConfig
from services.app import cli


def test_config_show_lists_every_key_with_its_resolved_value_and_doc(capsys):
    assert cli.main(["config", "show", "--preset", "heldout", "--variant", "avn", "--set", "ppo.lr=5e-4"]) == 0
    out = capsys.readouterr().out
    keys = [k for k, _, _ in cfgmod.describe(ClusterConfig)]
    lines = [ln for ln in out.splitlines() if not ln.startswith("    ")]
    assert [ln.split(" = ")[0] for ln in lines] == keys  # every key, in the dataclasses' order
    assert "ppo.lr = 0.0005  (changed)" in lines
    assert "model.audio_scale = 0.4  (changed)" in lines and "model.audio_shift = 4.6  (changed)" in lines  # heldout
    assert 'variant = "avn"' in lines  # the dataclass default: not marked
    assert any(ln.startswith("dist.") for ln in lines)  # the distributed section too
    doc = out.split("model.audio_scale = 0.4  (changed)\n", 1)[1].splitlines()[0]
    assert doc.startswith("    constant the spectrogram is multiplied by")


def test_config_show_json_is_the_config_a_run_records(capsys):
    assert cli.main(["config", "show", "--preset", "tiny", "--json"]) == 0
    import json
    got = json.loads(capsys.readouterr().out)
    cfg = cfgmod.from_dict(ClusterConfig, got)
    assert dataclasses.is_dataclass(cfg) and got["model"]["hidden_size"] == cfg.model.hidden_size


def test_config_show_refuses_an_unknown_key_with_one_line(capsys):
    assert cli.main(["config", "show", "--set", "ppo.nope=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: unknown config key 'ppo.nope'")
