"""One declaration per service's flags: --help documents every option, the command line saavn up builds parses
back to the same options, and the commands in deploy/docker-compose.yml are flags the services really take."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from saavn_common import options as optmod
from saavn_common.errors import ConfigError
from saavn_common.service import service_parser
from services.evaluator.options import EvaluatorOptions
from services.learner.options import LearnerOptions
from services.sim_worker.options import WorkerOptions

ROOT = Path(__file__).resolve().parents[1]
SERVICES = {"learner": LearnerOptions, "sim_worker": WorkerOptions, "evaluator": EvaluatorOptions}


def parser(role: str):
    return service_parser(SERVICES[role], prog=role, doc="x", role=role)


@pytest.mark.parametrize("role", sorted(SERVICES))
def test_help_documents_every_option(role):
    text = " ".join(parser(role).format_help().split())
    for f in dataclasses.fields(SERVICES[role]):
        if f.init and not f.name.startswith("_"):
            assert optmod.flag(f.name) in text, f.name
    docs = optmod._docs(SERVICES[role])
    missing = [f.name for f in dataclasses.fields(SERVICES[role]) if f.init and f.name not in docs
               and f.name != "log_level"]
    assert not missing, f"options without a docstring: {missing}"


def test_command_lines_parse_back_to_the_same_options(tmp_path):
    opts = {
        "learner": LearnerOptions(data_root=tmp_path, out=tmp_path / "run", run_id="r1", steps=500, resume=True,
                                  set=["ppo.lr=1e-3", "dist.chunks_per_update=2"], metrics_port=0, seed=3),
        "sim_worker": WorkerOptions(data_root=tmp_path, run_id="r1", seed=7, num_envs=2, exit_when_done=True),
        "evaluator": EvaluatorOptions(data_root=tmp_path, out=tmp_path / "run", run_id="r1", every=5, episodes=3,
                                      metrics_port=9103, metrics_addr="0.0.0.0"),
    }
    for role, o in opts.items():
        cmd = o.command("--connect", "tcp/127.0.0.1:7447")
        assert cmd[1:3] == ["-m", f"services.{role}"]
        args = parser(role).parse_args(cmd[3:])
        assert optmod.from_args(SERVICES[role], args) == o, role


def test_off_values_are_consistent_and_ranges_name_the_flag(tmp_path):
    for role, cls in SERVICES.items():
        extra = {"out": tmp_path} if role != "sim_worker" else {}
        o = cls(data_root=tmp_path, **extra)
        assert o.metrics_port is None and o.metrics_addr == "127.0.0.1", role  # no server unless asked; loopback
    args = parser("sim_worker").parse_args(["--data-root", str(tmp_path), "--num-envs", "0"])
    with pytest.raises(ConfigError, match="--num-envs must be in 1..1024"):
        optmod.from_args(WorkerOptions, args)


def _compose_commands() -> dict[str, list[str]]:
    compose = yaml.safe_load((ROOT / "deploy/docker-compose.yml").read_text())
    out = {}
    for svc in compose["services"].values():
        entry = svc.get("entrypoint") or []
        if len(entry) == 3 and entry[:2] == ["python", "-m"] and entry[2].startswith("services."):
            # ${VAR:-default} -> default, as compose substitutes it without a .env
            out[entry[2].split(".")[1]] = [re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", str(a)) for a in svc["command"]]
    return out


def test_compose_commands_are_flags_the_services_take():
    cmds = _compose_commands()
    assert set(cmds) == set(SERVICES)
    for role, argv in cmds.items():
        args = parser(role).parse_args(argv)  # an unknown or mistyped flag exits here
        opts = optmod.from_args(SERVICES[role], args)
        assert opts.metrics_port is not None and opts.metrics_addr == "0.0.0.0", role  # Prometheus scrapes them
