"""The benches' figures drawn by `saavn report`'s own plotting (services/app/report_plots.py), so a bench's report and
`saavn report` over the same runs look alike: the final scores of every run (each seed a dot, the mean over seeds
with a 95 % bootstrap CI, the random baseline dashed) and, where the run directories are still on disk, the learning
curves (mean over seeds with a 95 % bootstrap band; validation on held-out episodes when every run has it).

The final-score figure needs only the bench's JSON (learning.json, claim.json), so it can be redrawn after the run
directories are gone; the curves need the directories.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from saavn_common.errors import UserError  # noqa: E402
from saavn_common.evaluation.results import BASELINE, ResultRow  # noqa: E402
from services.app import report_plots  # noqa: E402
from services.app.report_sources import RunResults, load_run  # noqa: E402


def _row(cell: dict, env: str, split: str, variant: str, steps: int, episodes: int) -> ResultRow:
    agg = {**{m: v for m, v in cell.items() if isinstance(v, dict) and "mean" in v}, "episodes": {"n": episodes}}
    return ResultRow.from_aggregate(agg, run_id="bench", policy_version=0, split=split, env=env, variant=variant,
                                    steps=steps)


def runs_from_cells(entries: list[dict], random: dict[str, dict], split: str, episodes: int) -> list[RunResults]:
    """RunResults from a bench's per-run cells. ``entries``: {label, seed, steps, dir, cells: {env: {metric: {mean,
    se}}}}; ``random``: env -> the random baseline's cell. A run whose directory still exists keeps its curve."""
    out = []
    for e in entries:
        d = Path(e.get("dir") or ".")
        try:
            res = load_run(d) if (d / "config.json").is_file() else None
        except UserError:  # a half-deleted run directory: the figure still gets its final scores
            res = None
        if res is None:
            res = RunResults(d, e["label"], int(e["seed"]), int(e.get("steps", -1)), split, d)
        res.variant = e["label"]
        res.cells = {env: _row(c, env, split, e["label"], int(e.get("steps", -1)), episodes)
                     for env, c in e["cells"].items()}
        res.random = {}
        out.append(res)
    if out:
        out[0].random = {env: _row(c, env, split, BASELINE, -1, episodes) for env, c in random.items()}
    return out


def draw(runs: list[RunResults], report_dir: Path, title: str) -> list[Path]:
    """final_scores.png (+ .pdf) always; learning_curves.png (+ .pdf) when some run directory has a curve."""
    report_dir.mkdir(parents=True, exist_ok=True)
    made = [report_plots.plot_final_scores(runs, report_dir / "final_scores.png", title)]
    with_curves = [r for r in runs if r.curve]
    if with_curves:
        made.append(report_plots.plot_learning_curves(with_curves, report_dir / "learning_curves.png"))
    for p in made:
        if p is not None:
            print(f"wrote {p} and {p.with_suffix('.pdf').name}", flush=True)
    return [p for p in made if p is not None]


def claim_runs(res: dict) -> list[RunResults]:
    """bench/claim.py's claim.json (or its in-memory result) as runs: label = the variant's row name."""
    entries = [{"label": r["variant"], "seed": r["seed"], "steps": r["steps"], "dir": r.get("dir"),
                "cells": r["cells"]} for r in res["runs"].values()]
    split = "test (held-out houses)" if res.get("preset") == "heldout" else "test_telephone"
    return runs_from_cells(entries, res.get("random", {}), split, int(res.get("episodes") or 0)
                           * int(res.get("eval_seeds") or 1))


def learning_runs(res: dict, out: Path | None = None) -> list[RunResults]:
    """bench/learning.py's learning.json as runs: label = the variant and how it trained (`saavn train --local`;
    `saavn up` overlapped, lag 1; `saavn up` synchronous)."""
    names = {"local": "local", "dist": "up, lag 1", "sync": "up, synchronous"}
    entries = [{"label": f"{r['variant']} {names.get(r['path'], r['path'])}", "seed": r["seed"], "steps": r["steps"],
                "dir": str(out / name) if out else None, "cells": {e: r[e] for e in ("clean", "PVC_random") if e in r}}
               for name, r in res["runs"].items()]
    rnd = res.get("random", {})
    return runs_from_cells(entries, {"clean": rnd, "PVC_random": rnd} if rnd else {}, "test_telephone",
                           int(res.get("episodes") or 100))


def main() -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Redraw a bench report's figures from its JSON (claim.json or "
                                 "learning.json), e.g. after its run directories are gone.")
    ap.add_argument("report_json", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="directory for the figures (default: the JSON's)")
    args = ap.parse_args()
    try:
        res = json.loads(args.report_json.read_text())
        runs = claim_runs(res) if "command" in res and "claim" in str(res["command"]) else learning_runs(res)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"error: {args.report_json}: not a bench/claim.py or bench/learning.py report ({exc})", file=sys.stderr)
        return 2
    draw(runs, args.out or args.report_json.parent, title_for(res, runs))
    return 0


def title_for(res: dict, runs: list[RunResults]) -> str:
    return report_plots.final_scores_title(runs, res.get("commit", "?"))


if __name__ == "__main__":
    raise SystemExit(main())
