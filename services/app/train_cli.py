"""`saavn train-gym` (PPO core on a gymnasium benchmark), `saavn train --local` (single-process SAAVN) and
`saavn eval` (a checkpoint in the evaluation protocol's environments)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from saavn_common.errors import UserError

log = logging.getLogger(__name__)


def _train_gym(args: argparse.Namespace) -> int:
    from saavn_common.rl.train_gym import cli_config, train_gym

    if args.steps < 1:
        raise UserError("--steps must be >= 1")
    res = train_gym(args.env, seed=args.seed, steps=args.steps, num_envs=args.num_envs,
                    cfg=cli_config(args.lr, args.threads), target=args.target, window=args.window,
                    out=Path(args.out) if args.out else None, stop_at_target=args.stop_at_target)
    hit = "never" if res.steps_to_target is None else str(res.steps_to_target)
    print(f"{args.env} seed {args.seed}: steps to mean return >= {args.target:g} over the last {args.window} "
          f"episodes: {hit}; final mean {res.final_mean_return:.1f} after {res.steps} steps "
          f"({res.episodes} episodes, {res.wall_s:.0f} s)")
    return 0


def _train(args: argparse.Namespace) -> int:
    from saavn_common.data import SoundSpacesData
    from saavn_common.device import resolve_device
    from saavn_common.run_config import build_config
    from saavn_common.evaluation.rollouts import evaluate
    from saavn_common.env.config import AttackerConfig
    from saavn_common.env.metrics import format_table
    from saavn_common.atomic import atomic_write_text
    import dataclasses
    import json

    if not args.local:
        raise UserError("only --local training is run by `saavn train`; the distributed learner is a service "
                        "(see docs/architecture.md)")
    root = Path(args.data_root)
    if not root.is_dir():
        raise UserError(f"data root {root} does not exist; create it with `saavn data make --preset "
                        f"{args.preset if args.preset != 'paper' else 'tiny'} --out {root}`")
    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be >= 1 (got {args.steps})")
    out = Path(args.out)
    if args.resume:
        cfg_path = out / "config.json"
        if not cfg_path.is_file():
            raise UserError(f"--resume: {cfg_path} not found")
        from saavn_common import config as cfgmod
        from saavn_common.run_config import TrainConfig, saved_config
        cfg = cfgmod.from_dict(TrainConfig, cfgmod.apply_overrides(saved_config(json.loads(cfg_path.read_text())),
                                                                   args.set))
        if args.steps is not None:
            cfg = dataclasses.replace(cfg, steps=args.steps)
    else:
        if (out / "checkpoint.pt").exists():
            raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        cfg = build_config(args.preset, args.variant, args.steps or 100_000, args.set, args.seed, args.device,
                           args.num_envs)
    data = SoundSpacesData(root, cfg.dataset, missing_rirs=cfg.missing_rirs)
    if cfg.variant.strip().lower() == "random":
        # the random baseline trains nothing: evaluate it (clean and PVC_random-attacked)
        dev = resolve_device(cfg.device)
        res = {}
        for name, env_cfg in (("clean", dataclasses.replace(cfg.env, num_attackers=0)),
                              ("attacked_random", dataclasses.replace(cfg.env, num_attackers=cfg.num_attackers,
                                                                      attacker=AttackerConfig()))):
            res[name] = evaluate(data, cfg.eval_split, env_cfg, None, None, cfg.eval_episodes, cfg.num_envs,
                                 cfg.seed + 1, dev)
            print(format_table(res[name], f"random on {cfg.eval_split} ({name})"))
        atomic_write_text(out / "eval.json", json.dumps(res, indent=1))
        return 0
    return _train_local(data, cfg, out, args)


def _train_local(data, cfg, out: Path, args: argparse.Namespace) -> int:
    """Train, then the final evaluation (eval.json, the tables, TensorBoard's eval writer) and where things are."""
    import json

    from saavn_common.atomic import atomic_write_text
    from saavn_common.env.metrics import format_table
    from saavn_common.rl.train_local import LocalTrainer, final_evaluation
    from saavn_common.tensorboard_log import RunBoard, open_hint

    trainer = LocalTrainer(data, cfg, out, threads=args.threads)
    trainer.run(resume=args.resume)
    if cfg.eval_episodes > 0 and not args.no_eval:
        res = final_evaluation(trainer, cfg.eval_episodes)
        atomic_write_text(out / "eval.json", json.dumps(res, indent=1))
        board = RunBoard(out, "eval")  # the final evaluation beside the curves in TensorBoard (the agent's only)
        for name, agg in ((n, a) for n, a in res.items() if not n.startswith("random_")):
            board.eval_result(cfg.eval_split, name, trainer.step, trainer.update,
                              {k: v["mean"] for k, v in agg.items() if isinstance(v, dict) and "mean" in v})
        board.close()
        for name, agg in res.items():
            who = "random baseline" if name.startswith("random_") else cfg.variant
            print(format_table(agg, f"{who} on {cfg.eval_split} ({name.removeprefix('random_')})"))
    print(f"run directory: {out} (learning_curve.png, curve.jsonl, checkpoint.pt, eval.json)")
    print(f"TensorBoard: {open_hint(out)}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    import sys

    from saavn_common.evaluation import output as eval_output
    from saavn_common.evaluation.envs import parse_env_names
    from saavn_common.evaluation.tool import Request, run

    envs = parse_env_names(args.envs) if args.envs is not None else None  # a bad name: one line before any loading
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    report = run(Request(checkpoint=Path(args.checkpoint), data_root=Path(args.data_root), split=args.split,
                         envs=envs, attacker_from=Path(args.attacker_from) if args.attacker_from else None,
                         episodes=args.episodes, seeds=args.seeds, seed=args.seed, num_envs=args.num_envs,
                         num_attackers=args.num_attackers, dataset=args.dataset, device=args.device,
                         deterministic=args.deterministic, random_baseline=args.random_baseline))
    if args.out:
        paths = eval_output.write(report, Path(args.out))
        print(f"wrote {', '.join(str(p) for p in paths)}", file=sys.stderr)
    print(eval_output.json_text(report) if args.json else eval_output.markdown(report), end="")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("train", help="train a variant in one process (--local)")
    t.add_argument("--local", action="store_true", help="vector env + networks + update in this process")
    t.add_argument("--preset", default="tiny", help="tiny (small nets, fast), heldout (small nets, SoundSpaces "
                   "inputs; data preset heldout) or paper (appendix G sizes)")
    t.add_argument("--variant", default="avn", help="random, avn, saavn:P|V|C|PVC[,V=0.1,C=person6], idl, sa-mdp")
    t.add_argument("--steps", type=int, default=None, help="environment steps (default 100000)")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--data-root", default="data/tiny", help="SoundSpaces tree (saavn data make --preset tiny)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    t.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads (default ppo.threads = 1)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--num-envs", type=int, default=None)
    t.add_argument("--no-eval", action="store_true", help="skip the final test-split evaluation")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set ppo.lr=5e-4 --set model.fusion=multiply (repeatable)")
    t.set_defaults(func=_train)

    p = sub.add_parser("train-gym", help="train the PPO core on a gymnasium env (CartPole-v1 proof)")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=500_000)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1)")
    p.add_argument("--target", type=float, default=475.0)
    p.add_argument("--window", type=int, default=20, help="episodes in the running mean")
    p.add_argument("--out", default=None, help="directory for a JSON result with the learning curve")
    p.add_argument("--stop-at-target", action="store_true")
    p.set_defaults(func=_train_gym)

    from saavn_common.evaluation.envs import PROTOCOL_ENVS

    e = sub.add_parser("eval", help="score a checkpoint in the paper's evaluation environments (docs/evaluation.md)",
                       description="One table (Markdown; --out: eval.md, eval.csv, eval.json) of SPL, SSPL, SR, "
                                   "R_mean, DTG, NDTG, mean ± s.e. over seeds, in run-independent environments.")
    e.add_argument("--checkpoint", required=True, help="RUN_DIR/checkpoint.pt or RUN_DIR/checkpoints/best.pt")
    e.add_argument("--attacker-from", default=None, metavar="CKPT",
                   help="checkpoint whose learned attacker plays the *_learned envs (default: --checkpoint's own)")
    e.add_argument("--data-root", default="data/tiny", help="SoundSpaces tree")
    e.add_argument("--dataset", default=None, help="dataset folder (default: the checkpoint's run config)")
    e.add_argument("--split", default=None, help="episode split (default: the run config's eval_split)")
    e.add_argument("--envs", default=None,
                   help=f"comma list of clean, X_fix, X_random, X_learned (X ⊆ PVC), learned, each optionally "
                        f"[V=0.5,C=name,P=0..3,pool=heard|unheard,motion=sliding] (default: {','.join(PROTOCOL_ENVS)};"
                        " *_learned skipped when no attacker is available)")
    e.add_argument("--episodes", type=int, default=100, help="episodes per env and seed (N spread evenly over the split, which is "
                   "stored scene by scene; a smaller split is cycled)")
    e.add_argument("--seeds", type=int, default=5, help="seeds per env (default 5; the paper tests \"several times with different seeds\" and names no number)")
    e.add_argument("--seed", type=int, default=1, help="first seed (seeds SEED .. SEED+K-1)")
    e.add_argument("--num-envs", type=int, default=4, help="parallel environments")
    e.add_argument("--num-attackers", type=int, default=1, help="attackers in the fix/random envs")
    e.add_argument("--deterministic", action="store_true", help="greedy agent actions (default: sampled)")
    e.add_argument("--random-baseline", action="store_true", help="also score the random policy (perfect stopping)")
    e.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    e.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1; docs/evaluation.md: why)")
    e.add_argument("--json", action="store_true", help="print the JSON report instead of the Markdown table")
    e.add_argument("--out", default=None, help="directory for eval.md, eval.csv and eval.json")
    e.set_defaults(func=_eval)
