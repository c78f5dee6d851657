"""Learning reproducibility on the tiny preset: AVN and SAAVN:PVC, local and distributed (overlapped `dist` or
synchronous `sync` pacing, see PACING), several seeds.

Trains every (variant, path, seed) run that is not finished yet (a run directory whose checkpoint reached --steps is
reused, an unfinished one is resumed), then scores every run's final checkpoint on the same test episodes (clean and
PVC_random, sampled actions with a fixed seed) and writes, under --report:

    learning.json           per-run metrics (mean ± s.e. over the evaluation episodes) and wall times
    learning.md             per-seed table + mean ± s.e. over seeds, random-baseline row, machine line, commands
    final_scores.png        SR and SPL per run and env: seeds as dots, mean over seeds with a 95 % bootstrap CI (+ PDF)
    learning_curves.png     SR and SPL against env steps, mean over seeds with a 95 % bootstrap band (+ PDF)
                            (both drawn by `saavn report`'s plotting: bench/report_figures.py; the first can be
                            redrawn from learning.json alone: `python bench/report_figures.py learning.json`)

    python bench/learning.py --seeds 0 1 2 --steps 300000 --out runs/learning --report docs/results/learning

Local runs go --jobs at a time (one torch thread each); a distributed run (`saavn up`: router, learner, 2 sim
workers, evaluator) takes the whole machine, so those run one after another.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.machine_info import describe  # noqa: E402

# samdp, pv01: bench/claim.py's other rows (pv01: the paper's Table 1 SAAVN, position learned, V = 0.1, C = person6)
VARIANTS = {"avn": "avn", "pvc": "saavn:PVC", "samdp": "sa-mdp", "pv01": "saavn:P,V=0.1,C=person6"}
PATHS = ("local", "dist", "sync", "vtrace")
# `saavn up` with 2 workers, paced three ways: dist = overlapped (2 chunks per worker and version: sampling goes on
# during the update, nearly every update at lag 1; the default before e07b275), sync = synchronous (one chunk per
# worker and version, lag 0; the default since), vtrace = overlapped with every lag-1 chunk corrected
# (dist.stale_chunks=vtrace: today's log-probs as PPO's old policy, V-trace's truncated weights in the advantages)
PACING = {"dist": ["--set", "dist.worker_chunks_per_version=2", "--set", "dist.max_policy_lag=1"],
          "sync": ["--set", "dist.worker_chunks_per_version=1", "--set", "dist.max_policy_lag=0"],
          "vtrace": ["--set", "dist.worker_chunks_per_version=2", "--set", "dist.max_policy_lag=0",
                     "--set", "dist.stale_chunks=vtrace"]}


def run_dir(out: Path, variant: str, path: str, seed: int) -> Path:
    return out / f"{variant}-{path}-s{seed}"


def finished_steps(d: Path) -> int:
    from saavn_common.rl.curve import read_curve

    rows = read_curve(d)
    return int(rows[-1]["step"]) if rows else 0


def train_cmd(variant: str, path: str, seed: int, steps: int, d: Path, data_root: Path, preset: str = "tiny",
              up_args: tuple[str, ...] = ("--eval-every", "100000")) -> list[str]:
    """The training command of one run; ``up_args`` are the `saavn up` evaluator flags (default: no periodic
    evaluation, which keeps the CPU for training; bench/claim.py --preset heldout scores the val split for best.pt)."""
    saavn = [sys.executable, "-m", "services.app.cli"]
    resume = ["--resume"] if (d / "checkpoint.pt").exists() else []
    if path == "local":
        if resume:
            return [*saavn, "train", "--local", "--out", str(d), "--data-root", str(data_root), "--steps",
                    str(steps), "--no-eval", *resume]
        return [*saavn, "train", "--local", "--preset", preset, "--variant", VARIANTS[variant], "--steps", str(steps),
                "--seed", str(seed), "--out", str(d), "--data-root", str(data_root), "--no-eval",
                "--set", "log_every=50"]
    return [*saavn, "up", "--preset", preset, "--variant", VARIANTS[variant], "--workers", "2", "--steps", str(steps),
            "--seed", str(seed), "--out", str(d), "--data-root", str(data_root), *up_args,
            "--no-final-eval", *resume, *PACING[path], *extra_sets(variant, seed)]


EXTRA_SETS: dict[str, list[str]] = {}
"""variant key -> extra --set flags of its training command (bench/claim.py's variants beyond VARIANTS' own);
``{seed}`` in a flag is the run's seed."""


def extra_sets(variant: str, seed: int = 0) -> list[str]:
    return [f.replace("{seed}", str(seed)) for f in EXTRA_SETS.get(variant, [])]


def train(variant: str, path: str, seed: int, steps: int, out: Path, data_root: Path, preset: str = "tiny",
          up_args: tuple[str, ...] = ("--eval-every", "100000")) -> float:
    d = run_dir(out, variant, path, seed)
    if finished_steps(d) >= steps:
        return float(json.loads((d / "wall.json").read_text())["wall_s"]) if (d / "wall.json").is_file() else 0.0
    d.mkdir(parents=True, exist_ok=True)
    cmd = train_cmd(variant, path, seed, steps, d, data_root, preset, up_args)
    t0 = time.time()
    with open(d / "bench.log", "ab") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
    wall = time.time() - t0
    if rc != 0:
        raise SystemExit(f"error: {' '.join(cmd)} exited {rc} (see {d / 'bench.log'})")
    (d / "wall.json").write_text(json.dumps({"wall_s": wall, "cmd": cmd[2:]}))
    print(f"trained {d.name} in {wall:.0f} s", flush=True)
    return wall


def evaluate_all(runs: list[tuple[str, str, int]], out: Path, data_root: Path, episodes: int) -> dict:
    import torch

    from saavn_common.data import SoundSpacesData
    from saavn_common.evaluation.run_dirs import evaluate_run
    from saavn_common.evaluation.rollouts import evaluate
    from saavn_common.evaluation.run_dirs import eval_env
    from saavn_common.env.config import EnvConfig

    torch.set_num_threads(1)
    data = SoundSpacesData(data_root, "mp3d")
    res: dict = {"runs": {}}
    for variant, path, seed in runs:
        d = run_dir(out, variant, path, seed)
        cache = d / f"bench_eval_{episodes}.json"  # one evaluation per finished run (reruns of the report reuse it)
        if cache.is_file() and json.loads(cache.read_text()).get("steps") == finished_steps(d):
            r = json.loads(cache.read_text())["result"]
        else:
            r = evaluate_run(d, data, "test_telephone", episodes)
            cache.write_text(json.dumps({"steps": finished_steps(d), "result": r}))
        res["runs"][d.name] = {"variant": VARIANTS[variant], "path": path, "seed": seed, "steps": finished_steps(d),
                               "wall_s": json.loads((d / "wall.json").read_text())["wall_s"]
                               if (d / "wall.json").is_file() else None,
                               **{env: {m: r[env][m] for m in ("success", "spl", "sspl", "reward", "dtg")}
                                  for env in r}}
        print(f"evaluated {d.name}: clean SR {r['clean']['success']['mean']:.2f} SPL {r['clean']['spl']['mean']:.3f}"
              f" | PVC_random SR {r['PVC_random']['success']['mean']:.2f} SPL {r['PVC_random']['spl']['mean']:.3f}",
              flush=True)
    torch.manual_seed(1)
    rnd = evaluate(data, "test_telephone", eval_env("clean", EnvConfig(), 1), None, None, episodes, 8, 1,
                   torch.device("cpu"))
    res["random"] = {m: rnd[m] for m in ("success", "spl", "sspl", "reward", "dtg")}
    return res


def report(res: dict, out: Path, report_dir: Path, steps: int, episodes: int, commit: str, argv: list[str]) -> None:
    import numpy as np

    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "learning.json").write_text(json.dumps({"commit": commit, "machine": describe(), "episodes": episodes,
                                                          **res}, indent=1))
    cell = lambda m: f"{m['success']['mean']:.2f} / {m['spl']['mean']:.3f}"  # noqa: E731
    lines = [f"Commit `{commit}`, {steps} env steps per run, test split `test_telephone`, {episodes} episodes per "
             f"cell (sampled actions, seed 1). Cells: SR / SPL.", "",
             f"Machine: {describe()}", "", f"Command: `python bench/learning.py {' '.join(argv)}`", "",
             "| run | seed | clean SR / SPL | PVC_random SR / SPL | wall (s) |", "|---|---|---|---|---|"]
    rnd = res["random"]
    lines.append(f"| random (perfect stopping) | – | {cell(rnd)} | {cell(rnd)} | – |")
    groups: dict[str, list[dict]] = {}
    for name, r in res["runs"].items():
        key = f"{r['variant']} {r['path']}"
        groups.setdefault(key, []).append(r)
        wall = f"{r['wall_s']:.0f}" if r.get("wall_s") else "–"
        lines.append(f"| {key} | {r['seed']} | {cell(r['clean'])} | {cell(r['PVC_random'])} | {wall} |")
    lines += ["", "Mean ± s.e. over seeds:", "", "| run | seeds | clean SR | clean SPL | PVC_random SR | "
              "PVC_random SPL |", "|---|---|---|---|---|---|"]
    for key, rs in groups.items():
        def ms(env: str, m: str) -> str:
            v = np.array([r[env][m]["mean"] for r in rs])
            se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
            return f"{v.mean():.3f} ± {se:.3f}"
        lines.append(f"| {key} | {len(rs)} | {ms('clean', 'success')} | {ms('clean', 'spl')} | "
                     f"{ms('PVC_random', 'success')} | {ms('PVC_random', 'spl')} |")
    (report_dir / "learning.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(res, out, report_dir, commit)


def plot(res: dict, out: Path, report_dir: Path, commit: str) -> None:
    """final_scores.png from the cells; learning_curves.png (mean over seeds, 95 % band) from the run directories."""
    from bench.report_figures import draw, learning_runs, title_for

    runs = learning_runs(res, out)
    draw(runs, report_dir, title_for({"commit": commit}, runs))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=300_000)
    ap.add_argument("--variants", nargs="+", default=["avn", "pvc"], choices=list(VARIANTS))
    ap.add_argument("--paths", nargs="+", default=["local", "dist"], choices=list(PATHS))
    ap.add_argument("--out", type=Path, default=Path("runs/learning"))
    ap.add_argument("--data-root", type=Path, default=Path("data/tiny"))
    ap.add_argument("--report", type=Path, default=Path("runs/learning/report"))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2, help="local runs trained at once")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--eval-only", action="store_true",
                    help="train nothing: evaluate and report the runs of the matrix that reached --steps")
    args = ap.parse_args()
    if not (args.data_root / "manifest.json").is_file():
        subprocess.check_call([sys.executable, "-m", "services.app.cli", "data", "make", "--preset", "tiny", "--out",
                               str(args.data_root)])
    print(f"machine: {describe()}", flush=True)
    runs = [(v, p, s) for v in args.variants for p in args.paths for s in args.seeds]
    if args.eval_only:
        runs = [r for r in runs if finished_steps(run_dir(args.out, *r)) >= args.steps]
        if not runs:
            raise SystemExit(f"error: no run under {args.out} reached {args.steps} steps")
    else:
        local = [r for r in runs if r[1] == "local"]
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            list(pool.map(lambda r: train(*r, args.steps, args.out, args.data_root), local))
        for r in runs:
            if r[1] != "local":
                train(*r, args.steps, args.out, args.data_root)
    if args.train_only:
        return 0
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    res = evaluate_all(runs, args.out, args.data_root, args.episodes)
    report(res, args.out, args.report, args.steps, args.episodes, commit, sys.argv[1:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
