"""The paper's main claim at equal budget: AVN, SA-MDP and SAAVN:PVC, same env steps, several seeds, each trained
with `saavn up` (router, learner, 2 sim workers, synchronous pacing) on the tiny preset, then scored by `saavn eval`
in the same run-independent environments — clean (Table 1), the random attacker, and **every** run
against **each** SAAVN seed's learned attacker (Table 2's PVC_learned column, via ``--attacker-from``).

    python bench/claim.py --seeds 0 1 2 --steps 300000 --variants avn samdp pvc pv01 --out runs/learning \
        --ship docs/results/checkpoints --report docs/results/claim

Writes:
    <ship>/<variant>-s<seed>.pt   the final checkpoints without optimiser/RNG state (a few MB; `saavn eval` loads them)
    <report>/claim.json           every cell (mean, s.e. over evaluation seeds), wall times, commands, machine, commit
    <report>/claim.md             Table 1- and Table 2-style tables, mean ± s.e. over training seeds
    <report>/claim_curves.png     training SR / return against env steps, one line per seed

Training reuses finished runs (and resumes unfinished ones), evaluation is cached per checkpoint, so the report can
be rebuilt without retraining.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.learning import finished_steps, run_dir, train  # noqa: E402
from bench.machine_info import describe  # noqa: E402

ROWS = ("avn", "samdp", "pvc", "pv01")  # bench.learning.VARIANTS keys
LABEL = {"avn": "AVN", "samdp": "SA-MDP", "pvc": "SAAVN:PVC", "pv01": "SAAVN:P,V=0.1,C=person6"}
ENVS = ("clean", "PVC_random")
SAAVN = "pvc"  # whose learned attackers form the PVC_learned columns


def ship(d: Path, dest: Path) -> Path:
    """The run's final checkpoint without optimiser and RNG state: what `saavn eval` needs (agent, attacker, config)."""
    import torch

    from saavn_common.rl.checkpoint import read_checkpoint, write_checkpoint

    src = d / "checkpoint.pt"
    origin = {"path": str(src.resolve()), "mtime": src.stat().st_mtime}
    if dest.is_file() and read_checkpoint(dest, torch.device("cpu")).get("shipped_from") == origin:
        return dest  # the same run's same checkpoint: its evaluations stay cached
    st = read_checkpoint(src, torch.device("cpu"))
    write_checkpoint(dest, {**{k: v for k, v in st.items() if k not in ("learner", "rng", "actor", "envs")},
                            "shipped_from": origin})
    return dest


def saavn_eval(ckpt: Path, envs: str, args: argparse.Namespace, cache: Path, attacker: Path | None = None,
               baseline: bool = False) -> dict:
    """One `saavn eval --json` call (the exact command a user types); cached by its arguments."""
    cmd = ["saavn", "eval", "--checkpoint", str(ckpt), "--data-root", str(args.data_root), "--envs", envs,
           "--episodes", str(args.episodes), "--seeds", str(args.eval_seeds), "--json"]
    if attacker is not None:
        cmd += ["--attacker-from", str(attacker)]
    if baseline:
        cmd += ["--random-baseline"]
    key = " ".join(cmd)
    stamp = [ckpt.stat().st_mtime, attacker.stat().st_mtime if attacker is not None else None]
    if cache.is_file():
        hit = json.loads(cache.read_text())
        if hit.get("cmd") == key and hit.get("mtime") == stamp:
            return hit["result"]
    out = subprocess.run([sys.executable, "-m", "saavn_common.cli", *cmd[1:]], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"error: {key} exited {out.returncode}: {out.stderr.strip().splitlines()[-1:]}")
    result = json.loads(out.stdout)
    cache.write_text(json.dumps({"cmd": key, "mtime": stamp, "result": result}))
    return result


def cells(result: dict, policy: str = "agent") -> dict:
    """env -> {metric: {mean, se}} for one policy row of a `saavn eval --json` result."""
    return {e["env"]: {m: {"mean": v["mean"], "se": v["se"]} for m, v in e["policies"][policy]["metrics"].items()}
            for e in result["envs"] if policy in e["policies"]}


def evaluate(args: argparse.Namespace, shipped: dict[tuple[str, int], Path]) -> dict:
    cache = args.out / "eval-cache"
    cache.mkdir(parents=True, exist_ok=True)
    attackers = {s: p for (v, s), p in shipped.items() if v == SAAVN}
    res: dict = {"runs": {}}
    for (variant, seed), ckpt in shipped.items():
        first = (variant, seed) == next(iter(shipped))
        r = saavn_eval(ckpt, ",".join(ENVS), args, cache / f"{ckpt.stem}.json", baseline=first)
        row = cells(r)
        if first:
            res["random"] = cells(r, "random")
        for s, att in attackers.items():
            learned = saavn_eval(ckpt, "PVC_learned", args, cache / f"{ckpt.stem}-vs-s{s}.json", attacker=att)
            row[f"PVC_learned@s{s}"] = cells(learned)["PVC_learned"]
        d = run_dir(args.out, variant, "sync", seed)
        res["runs"][ckpt.stem] = {"variant": LABEL[variant], "seed": seed, "dir": str(d), "steps": finished_steps(d),
                                  "wall_s": wall_of(args.out, variant, seed), "cells": row}
        print(f"evaluated {ckpt.stem}: clean SPL {row['clean']['spl']['mean']:.3f}, PVC_learned SPL "
              + " ".join(f"{row[f'PVC_learned@s{s}']['spl']['mean']:.3f}" for s in attackers), flush=True)
    return res


def wall_of(out: Path, variant: str, seed: int) -> float | None:
    f = run_dir(out, variant, "sync", seed) / "wall.json"
    return float(json.loads(f.read_text())["wall_s"]) if f.is_file() else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=150_000)
    ap.add_argument("--variants", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--out", type=Path, default=Path("runs/claim"))
    ap.add_argument("--data-root", type=Path, default=Path("data/tiny"))
    ap.add_argument("--ship", type=Path, default=Path("docs/results/checkpoints"))
    ap.add_argument("--report", type=Path, default=Path("docs/results/claim"))
    ap.add_argument("--episodes", type=int, default=100, help="test episodes per env and evaluation seed")
    ap.add_argument("--eval-seeds", type=int, default=2, help="evaluation seeds per env (saavn eval --seeds)")
    ap.add_argument("--eval-only", action="store_true", help="train nothing: ship and score the runs that reached "
                    "--steps")
    ap.add_argument("--train-only", action="store_true")
    args = ap.parse_args()
    if not (args.data_root / "manifest.json").is_file():
        subprocess.check_call([sys.executable, "-m", "saavn_common.cli", "data", "make", "--preset", "tiny", "--out",
                               str(args.data_root)])
    print(f"machine: {describe()}", flush=True)
    missing = []
    for s in args.seeds:  # seed-major: an interrupted batch still has every variant for its first seeds
        for v in args.variants:
            if not args.eval_only:
                train(v, "sync", s, args.steps, args.out, args.data_root)
            elif finished_steps(run_dir(args.out, v, "sync", s)) < args.steps:
                missing.append(f"{v}-s{s}")
    if args.train_only:
        return 0
    if missing:
        print(f"not trained to {args.steps} steps (left out): {', '.join(missing)}", flush=True)
    args.ship.mkdir(parents=True, exist_ok=True)
    shipped = {(v, s): ship(run_dir(args.out, v, "sync", s), args.ship / f"{v}-s{s}.pt")
               for v in args.variants for s in args.seeds if f"{v}-s{s}" not in missing}
    if not any(v == SAAVN for v, _ in shipped):
        raise SystemExit(f"error: no {LABEL[SAAVN]} run reached {args.steps} steps: no learned attacker to play")
    res = evaluate(args, shipped)
    res["missing"] = missing
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    from bench.claim_report import write_report

    write_report(res, args, commit, sys.argv[1:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
