"""``saavn config show``: the resolved run configuration (preset ← config file ← ``--set``), every key with its value
and its docstring, so the ``--set`` keys are discoverable without reading the dataclasses."""

from __future__ import annotations

import argparse
import json
import textwrap

from saavn_common import config as cfgmod
from saavn_common.config import flat_keys
from saavn_common.run_config import PRESETS, ClusterConfig, build_cluster_config


def show(args: argparse.Namespace) -> int:
    cfg = build_cluster_config(args.preset, args.variant, args.steps, args.set, args.seed, args.device,
                               config_file=args.config)
    values = flat_keys(cfgmod.to_dict(cfg))
    if args.json:
        print(json.dumps(cfgmod.to_dict(cfg), indent=1))
        return 0
    rows = cfgmod.describe(ClusterConfig)
    defaults = flat_keys(cfgmod.to_dict(ClusterConfig()))
    for key, _default, doc in rows:
        if args.grep and args.grep not in key:
            continue
        value = json.dumps(values.get(key))
        mark = "" if value == json.dumps(defaults.get(key)) else "  (changed)"
        print(f"{key} = {value}{mark}")
        if doc and not args.brief:
            print(textwrap.fill(" ".join(doc.split()), width=110, initial_indent="    ", subsequent_indent="    "))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("config", help="the run configuration: every --set key with its value and meaning")
    csub = c.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    s = csub.add_parser("show", help="print the resolved config of a preset (+ --config file, --set overrides), each "
                        "key with its docstring; '(changed)' marks values that differ from the dataclass default")
    s.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="training preset")
    s.add_argument("--variant", default="saavn:PVC", help="training variant (e.g. avn, saavn:PVC, sa-mdp)")
    s.add_argument("--steps", type=int, default=150_000, help="environment steps")
    s.add_argument("--seed", type=int, default=0, help="seed")
    s.add_argument("--device", default="auto", help="cpu, cuda or auto")
    s.add_argument("--config", default=None, metavar="FILE", help="a YAML/TOML/JSON config file applied on the preset")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override (repeatable)")
    s.add_argument("--grep", default="", metavar="TEXT", help="only keys containing TEXT (e.g. ppo. or audio)")
    s.add_argument("--brief", action="store_true", help="keys and values only, no docstrings")
    s.add_argument("--json", action="store_true", help="the resolved config as JSON (what config.json records)")
    s.set_defaults(func=show)
