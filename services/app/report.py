"""``saavn report RUN_DIR [RUN_DIR ...] --out DIR``: one Markdown report over several runs, as the paper shows them.

``report.md`` holds the matrix (a row per run, labelled by variant and seed, the Random row, then the mean ± s.e.
over the seeds of each variant; a column per evaluation env; cells SPL / R_mean, best in bold), the robustness
tables (any further env columns, grouped by suite), and links to the PNGs beside it: all learning curves on one
figure, the attack-strength sweep (when the results have ``X[V=..]`` envs) and clean-vs-attacked trajectory maps of
a few test episodes. Numbers come from each run's own evaluation results (:mod:`.report_sources`) or, with
``--evaluate``, from the ``saavn eval`` machinery on its best (else last) checkpoint (:mod:`.report_eval`).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from saavn_common.atomic import atomic_write_text
from saavn_common.errors import UserError
from saavn_common.tensorboard_log import board_dir, open_hint
from services.app import report_plots as plots
from services.app.report_eval import EvalPlan, evaluate_runs, record_pairs, sweep_envs
from services.app.report_matrix import LOCAL_ENVS, MAIN, SWEEP, grouped_envs, matrix_section
from services.app.report_sources import RunResults, distinguish, load_run

log = logging.getLogger(__name__)


def _figures(runs: list[RunResults], out: Path) -> list[str]:
    lines: list[str] = ["## Learning curves", ""]
    png = plots.plot_learning_curves(runs, out / "learning_curves.png")
    lines += [f"![learning curves]({png.name}) ([PDF]({png.with_suffix('.pdf').name}))" if png
              else "(no run has a curve.jsonl yet)", ""]
    png = plots.plot_final_scores(runs, out / "final_scores.png")
    if png:
        lines += ["## Final scores", "", "Each run's matrix cells (above) as a figure: SR and SPL per env, every seed a "
                  "dot, the mean over seeds with a 95 % bootstrap CI, the random baseline dashed.", "",
                  f"![final scores]({png.name}) ([PDF]({png.with_suffix('.pdf').name}))", ""]
    png = plots.plot_sweep(runs, out / "attack_sweep.png")
    if png:
        lines += ["## Attack-strength sweep", "", "SPL against the fixed attacker volume V (mean ± s.e.).", "",
                  f"![attack-strength sweep]({png.name})", ""]
    return lines


def _trajectories(runs: list[RunResults], plan: EvalPlan | None, n: int, attacked: str | None, out: Path
                  ) -> list[str]:
    lines = ["## Trajectory maps", ""]
    if n <= 0:
        return []
    if plan is None or not plan.data_root.is_dir():
        return lines + [f"(not drawn: they need the data tree for test rollouts; "
                        f"{'--data-root ' + str(plan.data_root) + ' does not exist' if plan else 'pass --data-root'})",
                        ""]
    lines += ["Free space (light) and walls (dark) from the scene's navigation graph; the agent's path coloured by time "
              "(colour bar: step), the attacker's positions as dots sized by its volume (legend), goal = star. Left: "
              "clean; right: attacked (the same episode, start and goal). Each figure also as PDF beside the PNG.", ""]
    seen: set[str] = set()
    for i, res in enumerate(runs):
        if res.variant in seen:  # the first seed of each variant
            continue
        seen.add(res.variant)
        for j, (clean, att) in enumerate(record_pairs(res, plan, n, attacked)):
            name = f"trajectory_{i:02d}_{j}.png"
            plots.plot_trajectory_pair(clean, att, out / name, f"{res.label} — episode {clean[0].episode_id}: "
                                                               f"clean vs {att[0].env}")
            lines += [f"![{res.label} episode {clean[0].episode_id}]({name})", ""]
    return lines


def _sources(runs: list[RunResults]) -> list[str]:
    lines = ["## Runs", "", "| run | directory | variant | seed | steps | checkpoint | numbers from |",
             "|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r.label} | `{r.run_dir}` | {r.variant} | {r.seed} | {r.steps if r.steps >= 0 else '–'} | "
                     f"`{r.checkpoint.name}` | {r.source} |")
    return lines + [""]


def render(runs: list[RunResults], out: Path, plan: EvalPlan | None = None, trajectories: int = 2,
           attacked: str | None = None) -> str:
    groups = grouped_envs(runs)
    lines = ["# saavn report", "", "Cells: SPL / R_mean (± standard error: over episodes for one run's cell, over "
             "seeds for the mean rows); the best SPL and the best R_mean of each column in bold. Random: uniform "
             "motion with perfect stopping (the paper's 'Random' row).", ""]
    lines += _sources(runs)
    lines += ["## Evaluation matrix", ""]
    if MAIN in groups:
        lines += matrix_section(runs, groups[MAIN]) + [""]
        if any(e in LOCAL_ENVS for e in groups[MAIN]):
            lines += ["`attacked_random` / `attacked_own`: the local trainer's final evaluation (every head random; "
                      "the run's own attacker in its training setting), not the protocol's run-independent envs: "
                      "`--evaluate` scores every run in the same ones.", ""]
    else:
        lines += ["(no clean / attacker results yet: pass --evaluate --data-root D)", ""]
    if SWEEP in groups:
        lines += [f"### {SWEEP}", ""] + matrix_section(runs, groups[SWEEP]) + [""]
    rob = [g for g in groups if g not in (MAIN, SWEEP)]
    if rob:
        lines += ["## Robustness tables", ""]
        for g in rob:
            lines += [f"### {g}", ""] + matrix_section(runs, groups[g]) + [""]
    lines += _figures(runs, out)
    lines += _trajectories(runs, plan, trajectories, attacked, out)
    return "\n".join(lines).rstrip() + "\n"


def build_report(run_dirs: list[str | Path], out: str | Path, plan: EvalPlan | None = None, evaluate: bool = False,
                 trajectories: int = 2, attacked: str | None = None) -> Path:
    """Load the runs (a bad directory: one-line UserError before any work), optionally evaluate, write report.md."""
    runs = [load_run(d) for d in run_dirs]
    distinguish(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if evaluate:
        if plan is None or not plan.data_root.is_dir():
            raise UserError(f"--evaluate: data root {plan.data_root if plan else '?'} does not exist (--data-root)")
        evaluate_runs(runs, plan, out)
    path = out / "report.md"
    atomic_write_text(path, render(runs, out, plan, trajectories, attacked))
    return path


def _cli(args: argparse.Namespace) -> int:
    from saavn_common.evaluation.envs import parse_env_names

    envs = parse_env_names(args.envs) if args.envs else None
    if args.sweep:
        parse_env_names(sweep_envs(args.sweep))  # a bad base name: one line before any work
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    if args.episodes < 1 or args.seeds < 1 or args.num_envs < 1:
        raise UserError("--episodes, --seeds and --num-envs must be >= 1")
    plan = EvalPlan(Path(args.data_root), args.split, envs, args.sweep, args.episodes, args.seeds, args.num_envs,
                    Path(args.attacker_from) if args.attacker_from else None, args.device)
    path = build_report(args.run_dirs, args.out, plan, args.evaluate, args.trajectories, args.attacked_env)
    print(f"wrote {path}", file=sys.stderr)
    for d in args.run_dirs:  # the per-update curves of each run live in its TensorBoard events
        if board_dir(d).is_dir():
            print(f"TensorBoard of {d}: {open_hint(d)}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="one Markdown report (matrix, curves, sweep, trajectory maps) over runs",
                       description="report.md and PNGs over run directories (docs/evaluation.md, `saavn report`).")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                   help="run directories (saavn up or saavn train --local), or shipped checkpoint files (*.pt: no "
                   "curve; their numbers come from --evaluate)")
    p.add_argument("--out", required=True, help="directory for report.md and its PNGs")
    p.add_argument("--evaluate", action="store_true",
                   help="score each run's checkpoints/best.pt (else its last checkpoint) with saavn eval first")
    p.add_argument("--data-root", default="data/tiny", help="SoundSpaces tree (--evaluate, trajectory maps)")
    p.add_argument("--split", default=None, help="episode split (default: each run's eval_split)")
    p.add_argument("--envs", default=None, help="--evaluate: env list as saavn eval's (default: clean + Table 2)")
    p.add_argument("--sweep", nargs="?", const="PVC_fix", default=None, metavar="BASE",
                   help="--evaluate: also BASE[V=0.1] … BASE[V=0.9] (default base PVC_fix; e.g. P_learned)")
    p.add_argument("--episodes", type=int, default=20, help="--evaluate: episodes per env and seed")
    p.add_argument("--seeds", type=int, default=1, help="--evaluate: seeds per env")
    p.add_argument("--num-envs", type=int, default=2, help="parallel environments")
    p.add_argument("--attacker-from", default=None, metavar="CKPT", help="learned attacker for the *_learned envs")
    p.add_argument("--trajectories", type=int, default=2, help="test episodes drawn per variant (0: none)")
    p.add_argument("--attacked-env", default=None,
                   help="the attacked side of the maps (default PVC_learned with an attacker, else PVC_random)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.set_defaults(func=_cli)
