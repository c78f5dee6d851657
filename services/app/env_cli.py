"""``saavn env rollout``: play episodes with a baseline policy and print the navigation metrics."""

from __future__ import annotations

import argparse
import json
import logging

from saavn_common import config as cfgmod
from saavn_common.errors import ConfigError, UserError
from saavn_common.env.config import HEADS, AttackerConfig, EnvConfig
from saavn_common.env.metrics import LABELS, METRICS, format_table

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    env = sub.add_parser("env", help="the two-player navigation environment")
    esub = env.add_subparsers(dest="env_command", metavar="SUBCOMMAND")
    esub.required = True
    p = esub.add_parser("rollout", help="run episodes with a baseline policy and print SPL/SSPL/SR/R_mean/DTG/NDTG")
    p.add_argument("--data-root", required=True, help="SoundSpaces 1.0 data root (real or generated)")
    p.add_argument("--dataset", required=True, help="replica or mp3d")
    p.add_argument("--split", required=True, help="episode split, e.g. test_telephone")
    p.add_argument("--episodes", type=int, default=100, help="number of episodes (the split's first N, in order)")
    p.add_argument("--policy", choices=["random"], default="random",
                   help="random: uniform over forward/left/right with automatic STOP on the goal")
    p.add_argument("--attacker", default=None, metavar="SPEC",
                   help="add attacker(s), e.g. pos=random,vol=random,cat=random (modes random|fix; also "
                        "vol_motion=sliding, vol_fix=0.9, cat_fix=person6, cat_pool=unheard, pos_fix_action=0)")
    p.add_argument("--num-attackers", type=int, default=1, help="number of attackers when --attacker is given")
    p.add_argument("--num-envs", type=int, default=1, help="environments stepped together")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="EnvConfig override, e.g. depth_noise_std=0.05 or blind=true (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=cmd_rollout)
    q = esub.add_parser("rir-index", help="store RIR spectra at their overlap-save lengths (optional speed-up)",
                        description="Writes <data-root>/rir_spectra/<dataset>/<scene>.rirspec: complex64 RIR spectra, "
                                    "memory-mapped by the environments instead of an rfft per fresh attacker "
                                    "(observations are bit-identical). Re-run after regenerating RIRs.")
    q.add_argument("--data-root", required=True, help="SoundSpaces 1.0 data root (real or generated)")
    q.add_argument("--dataset", required=True, help="replica or mp3d")
    q.add_argument("--scene", action="append", default=None, help="only this scene (repeatable; default all)")
    q.add_argument("--lazy", action="store_true",
                   help="create empty (sparse) files that the environments fill as they meet RIRs")
    q.add_argument("--verify", action="store_true", help="check the CRC of every filled slot, clear bad ones")
    q.add_argument("--json", action="store_true", help="print one JSON object per scene")
    q.set_defaults(func=cmd_rir_index)


def _env_config(args) -> EnvConfig:
    base: dict = {"episode_order": "sequential"}
    cfg = cfgmod.load(EnvConfig, None, args.set, base=base)
    if args.attacker is not None:
        att = AttackerConfig.parse(args.attacker)
        learned = [h for h in HEADS if getattr(att, h) == "learned"]
        if learned:
            raise ConfigError(f"--attacker: head(s) {', '.join(learned)} are 'learned', but rollout has no "
                              "attacker policy (use random or fix)")
        if args.num_attackers < 1:
            raise ConfigError("--num-attackers must be >= 1 with --attacker")
        cfg.attacker = att
        cfg.num_attackers = args.num_attackers
    cfgmod._check_ranges(cfg, "")
    return cfg


def cmd_rollout(args) -> int:
    import torch

    from saavn_common.data import SoundSpacesData
    from saavn_common.evaluation.rollouts import evaluate

    if args.episodes < 1:
        raise UserError("--episodes must be >= 1")
    if args.num_envs < 1:
        raise UserError("--num-envs must be >= 1")
    cfg = _env_config(args)
    data = SoundSpacesData(args.data_root, args.dataset)
    n_split = len(data.episodes(args.split))
    if args.episodes > n_split:
        log.warning("%d episodes asked, the split has %d: episodes are replayed (with fresh random actions)",
                    args.episodes, n_split)
    agg = evaluate(data, args.split, cfg, None, None, args.episodes, args.num_envs, args.seed, torch.device("cpu"))
    eps = range(int(agg["episodes"]["n"]))
    if args.json:
        out = {LABELS[k]: agg[k]["mean"] for k in METRICS}
        out["se"] = {LABELS[k]: agg[k]["se"] for k in METRICS}
        out.update(length=agg["length"]["mean"], collisions=agg["collisions"]["mean"], episodes=len(eps),
                   dataset=args.dataset, split=args.split, policy=args.policy, attacker=args.attacker,
                   num_attackers=cfg.num_attackers, seed=args.seed)
        print(json.dumps(out))
    else:
        title = (f"{args.dataset}/{args.split}: policy={args.policy} "
                 f"attacker={args.attacker or 'none'} x{cfg.num_attackers} seed={args.seed}")
        print(format_table(agg, title))
    return 0


def cmd_rir_index(args) -> int:
    from saavn_common.data import SoundSpacesData
    from saavn_common.env import rir_index

    data = SoundSpacesData(args.data_root, args.dataset)
    if args.verify:
        reports = rir_index.verify(data.root, data.dataset)
    else:
        unknown = sorted(set(args.scene or ()) - set(data.scene_names))
        if unknown:
            raise UserError(f"--scene {unknown[0]}: not a scene of {data.root} ({data.dataset})")
        reports = rir_index.build(data, args.scene, fill=not args.lazy,
                                  progress=lambda name, az: log.info("%s: azimuth %d done", name, az))
    for r in reports:
        if args.json:
            print(json.dumps(r))
        else:
            print("  ".join(f"{k}={v / 2**20:.1f}MiB" if k.endswith("bytes") else f"{k}={v}" for k, v in r.items()))
    return 0
