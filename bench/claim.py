"""The paper's main claim at equal budget: AVN, SA-MDP and SAAVN:PVC, same env steps, several seeds, each trained
with `saavn up` (router, learner, 2 sim workers, synchronous pacing), then scored by `saavn eval` in the same
run-independent environments — clean (Table 1), the random attacker, and **every** run against **each** SAAVN
seed's learned attacker (Table 2's PVC_learned column, via ``--attacker-from``).

Two settings (``--preset``):

* ``heldout`` (the paper's: scenes unseen in training): the held-out benchmark (data preset heldout, 14/4/6
  houses). During training the evaluator scores the 208 validation episodes (clean) every ``--eval-every``
  versions and keeps the best as ``checkpoints/best.pt``; that checkpoint is shipped and scored on **all** 1 020
  test episodes × ``--eval-seeds``, plus the same checkpoint on 1 020 training-scene episodes (the seen column:
  the generalisation gap). ``pvcgoal`` is SAAVN:PVC whose attacker may also play the goal's own sound;
  ``pvcjoin`` is SAAVN:PVC whose attacker joins a trained agent: the run starts from ``<ship>/avn-s<seed>.pt``
  (``init_agent``) at that checkpoint's step, so the budget is the same total (``--learned-from pvcjoin`` makes its
  attackers the PVC_learned columns); ``pvcjoinlr`` is the same join at the paper's learning rate, 2.5e-4, and
  ``samdpjoinlr`` / ``pv01joinlr`` start SA-MDP and SAAVN:P,V=0.1,C=person6 from the same checkpoints at that rate.
  ``avnjoinlr`` is their control: AVN continued from its own best.pt at that rate, with no attacker.
  ``pvcgoaljoinlr`` is ``pvcjoinlr`` with the decoy attacker of ``pvcgoal`` (the goal's own sound allowed).

      python bench/claim.py --preset heldout --seeds 0 1 2 --steps 600000 --variants avn pvc --out runs/heldout

* ``tiny`` (the earlier table; test episodes in the training houses), final checkpoints:

      python bench/claim.py --seeds 0 1 2 --steps 300000 --variants avn samdp pvc pv01 --out runs/learning \
          --ship docs/results/checkpoints --report docs/results/claim

Writes:
    <ship>/<variant>-s<seed>.pt   the final checkpoints without optimiser/RNG state (a few MB; `saavn eval` loads them)
    <report>/claim.json           every cell (mean, s.e. over evaluation seeds), wall times, commands, machine, commit
    <report>/claim.md             Table 1- and Table 2-style tables, mean ± s.e. over training seeds
    <report>/final_scores.png     SR and SPL per variant and env: seeds as dots, mean with a 95 % bootstrap CI (+ PDF)
    <report>/learning_curves.png  SR and SPL against env steps (validation on held-out episodes when every run has
                                  it), mean over seeds with a 95 % bootstrap band (+ PDF); both by `saavn report`'s
                                  plotting (bench/report_figures.py)

Training reuses finished runs (and resumes unfinished ones), evaluation is cached per checkpoint content and
command (bench/claim_cells.py), so the report can be rebuilt without retraining. ``--cells DIR`` makes a committed
folder of cells the cache: the standardised held-out table is rebuilt from a fresh clone, scoring only what is new,
with

      python bench/claim.py --preset heldout --eval-only --seeds 0 1 2 --variants avn pvc --steps 819200 \
          --out docs/results/runs/heldout-std --ship docs/results/checkpoints/heldout-std \
          --cells docs/results/heldout-std/test --report docs/results/heldout-std \
          --random-from clean=docs/results/heldout/random-test-clean.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.claim_cells import find_cell, sha256_of, stamp_of, write_cell  # noqa: E402
from bench.learning import EXTRA_SETS, VARIANTS, finished_steps, run_dir, train  # noqa: E402
from bench.machine_info import describe  # noqa: E402
from saavn_common.data.layout import MANIFEST  # noqa: E402

ROWS = ("avn", "samdp", "pvc", "pv01", "pvcgoal", "pvcjoin", "pvcjoinlr", "samdpjoinlr", "pv01joinlr", "avnjoinlr",
        "pvcgoaljoinlr")
LABEL = {"avn": "AVN", "samdp": "SA-MDP", "pvc": "SAAVN:PVC", "pv01": "SAAVN:P,V=0.1,C=person6",
         "pvcgoal": "SAAVN:PVC (goal-sound decoy)", "pvcjoin": "SAAVN:PVC (attacker joins AVN's best)",
         "pvcjoinlr": "SAAVN:PVC (attacker joins AVN's best, lr 2.5e-4)",
         "samdpjoinlr": "SA-MDP (from AVN's best, lr 2.5e-4)",
         "pv01joinlr": "SAAVN:P,V=0.1,C=person6 (attacker joins AVN's best, lr 2.5e-4)",
         "avnjoinlr": "AVN (continued from its best, lr 2.5e-4)",
         "pvcgoaljoinlr": "SAAVN:PVC, goal-sound decoy (attacker joins AVN's best, lr 2.5e-4)"}
ENVS = ["clean", "PVC_random"]
SAAVN = "pvc"  # whose learned attackers form the PVC_learned columns
DECOY = "pvcgoal"  # its attacker may also play the goal's own sound (the paper's A^cat lists 'telephone')
VARIANTS[DECOY] = "saavn:PVC"
EXTRA_SETS[DECOY] = ["--set", "env.attacker.cat_pool=heard+goal", "--set", "env.attacker.cat_head=heard+goal"]
JOINED = "pvcjoin"  # SAAVN:PVC whose agent starts as the same seed's shipped AVN best.pt (init_agent; --ship)
VARIANTS[JOINED] = "saavn:PVC"
# the same join at the paper's learning rate (appendix G: 2.5e-4; the heldout preset's 2e-3 is 8x it): at 2e-3 the
# joined agents lost their clean navigation against an almost random attacker (docs/results.md)
JOINED_LR = "pvcjoinlr"
VARIANTS[JOINED_LR] = "saavn:PVC"
# the other robust rows started the same way, so that every robust method at this budget starts from the same agent;
# avnjoinlr is their control: AVN itself continued the same way, no attacker (what the lower rate alone does)
JOINED_OTHERS = {"samdpjoinlr": "samdp", "pv01joinlr": "pv01", "avnjoinlr": "avn"}
VARIANTS.update({v: VARIANTS[base] for v, base in JOINED_OTHERS.items()})
DECOY_JOINED = "pvcgoaljoinlr"  # the decoy attacker (goal's own sound allowed) joined the same way as pvcjoinlr
VARIANTS[DECOY_JOINED] = "saavn:PVC"


@dataclass(frozen=True)
class Setting:
    """How one --preset trains, selects and scores its runs."""

    data_root: str
    ship: str
    report: str
    episodes: int
    """test episodes per cell and evaluation seed (0 = the whole split)"""
    selection: str
    """'best': the evaluator's best validation checkpoint (checkpoints/best.pt); 'final': checkpoint.pt"""
    seen_split: str = ""
    """a split of the training scenes to score the same checkpoints on (the generalisation gap), or none"""
    up_args: tuple[str, ...] = ("--eval-every", "100000")


SETTINGS = {
    "tiny": Setting("data/tiny", "docs/results/checkpoints", "docs/results/claim", 100, "final"),
    # val every 150 versions (77 k env steps at 8 envs x 64 steps): ~8-13 validation points per run; 208 = the val split
    "heldout": Setting("data/heldout", "docs/results/checkpoints/heldout", "docs/results/heldout", 0, "best",
                       "train_telephone", ("--eval-every", "150", "--eval-episodes", "208", "--eval-envs", "clean")),
}


def ship(d: Path, dest: Path, selection: str = "final") -> Path:
    """The run's final (or best validation) checkpoint without optimiser and RNG state: what `saavn eval` needs
    (agent, attacker, config; best.pt also says which version it is and its validation scores)."""
    import torch

    from saavn_common.rl.checkpoint import read_checkpoint, write_checkpoint

    src = d / ("checkpoints/best.pt" if selection == "best" else "checkpoint.pt")
    if not src.is_file():
        raise SystemExit(f"error: {src} is missing (no validation evaluation finished in that run?)")
    st = read_checkpoint(src, torch.device("cpu"))
    kept = {k: v for k, v in st.items() if k not in ("learner", "rng", "actor", "envs")}
    if dest.is_file():
        old = read_checkpoint(dest, torch.device("cpu"))
        if same_state({k: v for k, v in old.items() if k != "shipped_from"}, kept):
            return dest  # the same weights (from this run or a copy of it): the file and its cells stay
    write_checkpoint(dest, {**kept, "shipped_from": {"path": str(src.resolve()), "sha256": sha256_of(src)}})
    return dest


def same_state(a: object, b: object) -> bool:
    """Equal checkpoint contents: tensors element for element, containers recursively."""
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape and bool(
            torch.equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b


def saavn_eval(ckpt: Path, envs: str, args: argparse.Namespace, cache: Path, attacker: Path | None = None,
               baseline: bool = False, split: str | None = None, seeds: int | None = None) -> dict:
    """One `saavn eval --json` call (the exact command a user types); cached by its arguments and the checkpoints'
    contents (bench/claim_cells.py), in --cells when given."""
    cmd = ["saavn", "eval", "--checkpoint", str(ckpt), "--data-root", str(args.data_root), "--envs", envs,
           "--episodes", str(args.episodes), "--seeds", str(seeds or args.eval_seeds), "--json"]
    if split:
        cmd += ["--split", split]
    if attacker is not None:
        cmd += ["--attacker-from", str(attacker)]
    if baseline:
        cmd += ["--random-baseline"]
    key = " ".join(cmd)
    stamp = stamp_of(ckpt, attacker)
    hit = find_cell(cache.parent, key, stamp, getattr(args, "data_versions", None))
    if hit is not None:
        return hit
    out = subprocess.run([sys.executable, "-m", "services.app.cli", *cmd[1:]], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"error: {key} exited {out.returncode}: {out.stderr.strip().splitlines()[-1:]}")
    result = json.loads(out.stdout)
    write_cell(cache, key, stamp, result)
    return result


def cells(result: dict, policy: str = "agent") -> dict:
    """env -> {metric: {mean, se}} for one policy row of a `saavn eval --json` result."""
    return {e["env"]: {m: {"mean": v["mean"], "se": v["se"]} for m, v in e["policies"][policy]["metrics"].items()}
            for e in result["envs"] if policy in e["policies"]}


def decoy_attackers(shipped: dict[tuple[str, int], Path]) -> dict[str, Path]:
    """The shipped goal-sound decoy attackers by column name: pvcgoal's keep their old names (s0, ...), the joined
    decoy's name its variant (pvcgoaljoinlr-s2)."""
    return {(f"s{s}" if v == DECOY else f"{v}-s{s}"): p for (v, s), p in shipped.items() if v in (DECOY, DECOY_JOINED)}


def evaluate(args: argparse.Namespace, shipped: dict[tuple[str, int], Path]) -> dict:
    """Every cell of every shipped run; the `saavn eval` calls go ``--jobs`` at a time (each is one process)."""
    from concurrent.futures import ThreadPoolExecutor

    cache = args.cells or args.out / "eval-cache"
    cache.mkdir(parents=True, exist_ok=True)
    chosen = args.attackers  # None: every shipped SAAVN seed's attacker
    tag = "" if args.learned_from == SAAVN else f"{args.learned_from}-"  # the pvc columns keep their old names
    attackers = {f"{tag}s{s}": p for (v, s), p in shipped.items()
                 if v == args.learned_from and (chosen is None or s in chosen)}
    decoys = decoy_attackers(shipped)
    heldout = bool(args.setting.seen_split)  # the random baseline is scored once, apart from the runs' cells
    seen = "" if args.no_seen else args.setting.seen_split
    first_ckpt = next(iter(shipped.values()))
    pool = ThreadPoolExecutor(max(1, args.jobs))
    jobs: dict = {}
    for (variant, seed), ckpt in shipped.items():
        first = ckpt == first_ckpt
        # tiny: the random baseline with the first run's seeds; heldout: once, one evaluation seed (random walks
        # of up to 500 steps on 1 020 episodes cost more than every trained agent's cells together)
        jobs[ckpt, "main"] = pool.submit(saavn_eval, ckpt, ",".join(ENVS), args, cache / f"{ckpt.stem}.json",
                                         baseline=first and not heldout)
        for name, att in attackers.items():
            if args.own_attacker and name != f"{tag}s{seed}":
                continue  # the diagonal only: this run against its own training seed's attacker
            col = "PVC_learned@own" if args.own_attacker else f"PVC_learned@{name}"
            jobs[ckpt, col] = pool.submit(
                saavn_eval, ckpt, "PVC_learned", args, cache / f"{ckpt.stem}-vs-{name}.json", attacker=att)
        for name, att in decoys.items():
            jobs[ckpt, f"PVCgoal_learned@{name}"] = pool.submit(
                saavn_eval, ckpt, "PVC_learned", args, cache / f"{ckpt.stem}-vs-goal-{name}.json", attacker=att)
        if seen:
            jobs[ckpt, "seen_clean"] = pool.submit(saavn_eval, ckpt, "clean", args, cache / f"{ckpt.stem}-seen.json",
                                                   split=seen)
    if heldout and not args.random_from:
        jobs[first_ckpt, "random"] = pool.submit(saavn_eval, first_ckpt, ",".join(ENVS), args, cache / "random.json",
                                                 baseline=True, seeds=1)
    res: dict = {"runs": {}}
    for (variant, seed), ckpt in shipped.items():
        r = jobs[ckpt, "main"].result()
        row = cells(r)
        if ckpt == first_ckpt:
            res["random"] = (random_from(args.random_from) if args.random_from else
                             cells((jobs[ckpt, "random"] if heldout else jobs[ckpt, "main"]).result(), "random"))
        for key, fut in jobs.items():
            if key[0] == ckpt and key[1] not in ("main", "random"):
                got = cells(fut.result())
                row[key[1]] = got["clean"] if key[1] == "seen_clean" else got["PVC_learned"]
        d = run_dir(args.out, variant, "sync", seed)
        best = d / "eval" / "best.json"
        res["runs"][ckpt.stem] = {"variant": LABEL[variant], "seed": seed, "dir": str(d), "steps": finished_steps(d),
                                  "wall_s": wall_of(args.out, variant, seed), "cells": row,
                                  "best": json.loads(best.read_text()) if best.is_file() else None}
        learned = sorted(k for k in row if k.startswith("PVC_learned@"))
        print(f"evaluated {ckpt.stem}: clean SPL {row['clean']['spl']['mean']:.3f}"
              + (", PVC_learned SPL " if learned else "")
              + " ".join(f"{row[k]['spl']['mean']:.3f}" for k in learned), flush=True)
    pool.shutdown()
    return res


def random_from(spec: list[str]) -> dict:
    """The Random row from `saavn env rollout --policy random --json` files, ENV=FILE each (the same episodes,
    sampled with its own seed): env -> {metric: {mean, se}}."""
    from saavn_common.env.metrics import LABELS, METRICS

    out = {}
    for item in spec:
        env, _, path = item.partition("=")
        r = json.loads(Path(path).read_text())
        out[env] = {m: {"mean": r[LABELS[m]], "se": r["se"][LABELS[m]]} for m in METRICS}
    return out


def wall_of(out: Path, variant: str, seed: int) -> float | None:
    f = run_dir(out, variant, "sync", seed) / "wall.json"
    return float(json.loads(f.read_text())["wall_s"]) if f.is_file() else None


def parse_args() -> argparse.Namespace:
    """The batch's options, with the --preset's defaults filled in (data root, ship/report folders, episodes)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=list(SETTINGS), default="tiny", help="heldout: unseen test scenes, best "
                    "validation checkpoints; tiny: the earlier table (test episodes in the training houses)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                    help="a config override for every training run of this batch (recorded in each run's config)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=150_000)
    ap.add_argument("--variants", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--out", type=Path, default=Path("runs/claim"))
    ap.add_argument("--data-root", type=Path, default=None)
    ap.add_argument("--ship", type=Path, default=None)
    ap.add_argument("--report", type=Path, default=None)
    ap.add_argument("--cells", type=Path, default=None, help="a folder of committed `saavn eval --json` cells "
                    "(bench/claim_cells.py): the cells found there are reused, the rest are scored and added to it "
                    "(default: <out>/eval-cache)")
    ap.add_argument("--episodes", type=int, default=None, help="test episodes per env and evaluation seed "
                    "(default: tiny 100, heldout the whole test split)")
    ap.add_argument("--eval-seeds", type=int, default=2, help="evaluation seeds per env (saavn eval --seeds)")
    ap.add_argument("--eval-only", action="store_true", help="train nothing: ship and score the runs that reached "
                    "--steps")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--random-from", nargs="+", default=None, metavar="ENV=FILE", help="the Random row from "
                    "`saavn env rollout --policy random --json` output (e.g. clean=random.json) instead of `saavn "
                    "eval --random-baseline`")
    ap.add_argument("--attackers", type=int, nargs="+", default=None, metavar="SEED", help="the SAAVN:PVC seeds "
                    "whose learned attackers form the PVC_learned columns (default: every shipped one)")
    ap.add_argument("--own-attacker", action="store_true", help="each run faces only the learned attacker of its "
                    "own training seed (one PVC_learned cell per run instead of one per attacker seed)")
    ap.add_argument("--learned-from", choices=[SAAVN, JOINED, JOINED_LR], default=SAAVN, help="the variant whose "
                    f"learned attackers form the PVC_learned columns (default {SAAVN})")
    ap.add_argument("--no-seen", action="store_true", help="leave out the seen column (the same checkpoints on "
                    "training-house episodes; each cell costs as much as a clean test cell)")
    ap.add_argument("--jobs", type=int, default=2, help="`saavn eval` processes at a time (default 2: the cores)")
    ap.add_argument("--envs", default="clean,PVC_random", help="the attacker-independent envs of every run "
                    "(default clean,PVC_random)")
    args = ap.parse_args()
    args.setting = st = SETTINGS[args.preset]
    ENVS[:] = args.envs.split(",")
    args.data_root = args.data_root or Path(st.data_root)
    args.ship, args.report = args.ship or Path(st.ship), args.report or Path(st.report)
    args.episodes = st.episodes if args.episodes is None else args.episodes
    EXTRA_SETS[JOINED] = ["--set", f"init_agent={args.ship}/avn-s{{seed}}.pt"]
    EXTRA_SETS[JOINED_LR] = [*EXTRA_SETS[JOINED], "--set", "ppo.lr=2.5e-4"]
    for v in JOINED_OTHERS:
        EXTRA_SETS[v] = EXTRA_SETS[JOINED_LR]
    EXTRA_SETS[DECOY_JOINED] = [*EXTRA_SETS[JOINED_LR], *EXTRA_SETS[DECOY]]
    args.learned_label = LABEL[args.learned_from]
    return args


def main() -> int:
    args = parse_args()
    manifest = args.data_root / MANIFEST
    if not manifest.is_file():
        subprocess.check_call([sys.executable, "-m", "services.app.cli", "data", "make", "--preset", args.preset,
                               "--out", str(args.data_root)])
    print(f"machine: {describe()}", flush=True)
    # the releases the tree was made with: a committed cell of another tree is rescored (bench/claim_cells.py)
    args.data_versions = json.loads(manifest.read_text()).get("versions")
    if not args.episodes:
        from saavn_common.data import SoundSpacesData

        args.episodes = len(SoundSpacesData(args.data_root, "mp3d").episodes("test_telephone"))
    missing = []
    for s in args.seeds:  # seed-major: an interrupted batch still has every variant for its first seeds
        for v in args.variants:
            if not args.eval_only:
                train(v, "sync", s, args.steps, args.out, args.data_root, args.preset,
                      (*args.setting.up_args, *(f for kv in args.sets for f in ("--set", kv))))
            elif finished_steps(run_dir(args.out, v, "sync", s)) < args.steps:
                missing.append(f"{v}-s{s}")
    if args.train_only:
        return 0
    if missing:
        print(f"not trained to {args.steps} steps (left out): {', '.join(missing)}", flush=True)
    args.ship.mkdir(parents=True, exist_ok=True)
    shipped = {(v, s): ship(run_dir(args.out, v, "sync", s), args.ship / f"{v}-s{s}.pt", args.setting.selection)
               for v in args.variants for s in args.seeds if f"{v}-s{s}" not in missing}
    if not any(v == args.learned_from for v, _ in shipped):
        print(f"no {LABEL[args.learned_from]} run reached {args.steps} steps: no learned attacker, no PVC_learned "
              "column", flush=True)
    res = evaluate(args, shipped)
    res["missing"] = missing
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    from bench.claim_report import write_report

    write_report(res, args, commit, sys.argv[1:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
