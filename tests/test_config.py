"""Config files and overrides are validated with one-line errors that name the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import pytest

from saavn_common import config
from saavn_common.errors import ConfigError


@dataclass
class Inner:
    lr: float = 2.5e-4
    """Adam learning rate."""
    epochs: int = 4
    """PPO epochs per update."""
    _ranges: ClassVar[dict] = {"lr": (0.0, 1.0), "epochs": (1, None)}


@dataclass
class Outer:
    name: str = "run"
    """Run name."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to run the networks."""
    record: bool = False
    """Write MCAP recordings."""
    ppo: Inner = field(default_factory=Inner)
    """PPO settings."""


def test_defaults_file_and_overrides_compose(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: exp1\nppo:\n  epochs: 2\n")
    cfg = config.load(Outer, f, ["ppo.lr=1e-3", "record=true"])
    assert (cfg.name, cfg.ppo.epochs, cfg.ppo.lr, cfg.record) == ("exp1", 2, 1e-3, True)
    t = tmp_path / "c.toml"
    t.write_text('device = "cpu"\n[ppo]\nlr = 0.01\n')
    cfg = config.load(Outer, t)
    assert cfg.device == "cpu" and cfg.ppo.lr == 0.01 and cfg.ppo.epochs == 4


@pytest.mark.parametrize("override, message", [
    (["ppo.lrr=1"], "unknown config key 'ppo.lrr'"),
    (["ppo.epochs=two"], "config key 'ppo.epochs': expected an integer"),
    (["ppo.lr=5"], "config key 'ppo.lr': 5.0 is out of range [0.0, 1.0]"),
    (["ppo.epochs=0"], "config key 'ppo.epochs': 0 is out of range [1, inf]"),
    (["device=tpu"], "config key 'device': 'tpu' is not one of"),
    (["record=maybe"], "config key 'record': expected true/false"),
    (["noequals"], "must look like key.sub=value"),
])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as exc:
        config.load(Outer, None, override)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_unparseable_and_missing_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        config.load(Outer, bad)
    with pytest.raises(ConfigError, match="config file not found"):
        config.load(Outer, tmp_path / "none.yaml")


def test_field_docstrings_are_the_help_text():
    docs = config.field_docs(Inner)
    assert docs == {"lr": "Adam learning rate.", "epochs": "PPO epochs per update."}
    rows = dict((k, d) for k, _, d in config.describe(Outer))
    assert rows["ppo.lr"] == "Adam learning rate." and rows["device"] == "Where to run the networks."


def test_round_trip_through_dict():
    cfg = config.load(Outer, None, ["ppo.epochs=7"])
    assert config.from_dict(Outer, config.to_dict(cfg)) == cfg


def test_atomic_writes_replace_whole_files_readable_by_others(tmp_path):
    import os
    import stat

    from saavn_common.atomic import atomic_open, atomic_write_text

    p = tmp_path / "out.json"
    atomic_write_text(p, "one")
    assert p.read_text() == "one" and stat.S_IMODE(os.stat(p).st_mode) == 0o644
    with pytest.raises(RuntimeError):
        with atomic_open(p, "w") as fh:
            fh.write("partial")
            raise RuntimeError("crash mid-write")
    assert p.read_text() == "one"  # the old file survives a failed write, no temp file left behind
    assert [f.name for f in tmp_path.iterdir()] == ["out.json"]
