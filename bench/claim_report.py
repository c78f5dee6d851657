"""Tables and figure of bench/claim.py: Table 1 (clean) and Table 2 (attacked) in the paper's layout, mean ± s.e.
over training seeds, each cell's evaluation itself a mean over `saavn eval --seeds` × `--episodes` test episodes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench.machine_info import describe
from saavn_common.config import flat_keys, to_dict
from saavn_common.run_config import load_saved


def over_seeds(runs: list[dict], env: str, metric: str) -> tuple[float, float]:
    """Mean and standard error over training seeds of one cell (each seed's own evaluation mean)."""
    v = np.array([r["cells"][env][metric]["mean"] for r in runs], dtype=float)
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def learned_columns(res: dict) -> list[str]:
    first = next(iter(res["runs"].values()))["cells"]
    return sorted(k for k in first if k.startswith("PVC_learned@"))


def with_learned_mean(res: dict) -> None:
    """Each run's PVC_learned cell: its mean over the SAAVN seeds' attackers (the per-attacker cells stay)."""
    cols = learned_columns(res)
    if not cols:
        return
    for r in res["runs"].values():
        r["cells"]["PVC_learned"] = {m: {"mean": float(np.mean([r["cells"][c][m]["mean"] for c in cols])),
                                         "se": float(np.mean([r["cells"][c][m]["se"] for c in cols]))}
                                     for m in r["cells"][cols[0]]}


def groups(res: dict) -> dict[str, list[dict]]:
    g: dict[str, list[dict]] = {}
    for r in res["runs"].values():
        g.setdefault(r["variant"], []).append(r)
    return g


def matrix(res: dict, envs: list[str]) -> list[str]:
    """Rows = variants (mean ± s.e. over seeds) and Random; cells SPL / R_mean; best SPL of each column in bold."""
    g = groups(res)
    best = {e: max(over_seeds(rs, e, "spl")[0] for rs in g.values()) for e in envs}
    lines = ["| trained | seeds | " + " | ".join(envs) + " |", "|---|---|" + "---|" * len(envs)]
    rnd = res["random"]  # played in the first call's envs (clean, fixed, random attackers)
    lines.append("| Random (perfect stopping) | – | " + " | ".join(
        f"{rnd[e]['spl']['mean']:.3f} / {rnd[e]['reward']['mean']:.1f}" if e in rnd else "–" for e in envs) + " |")
    for variant, rs in g.items():
        row = []
        for e in envs:
            (spl, spl_se), (rm, rm_se) = over_seeds(rs, e, "spl"), over_seeds(rs, e, "reward")
            # one seed has no spread over seeds to show (its cell's own s.e. is over episodes: claim.json)
            cell = f"{spl:.3f} ± {spl_se:.3f} / {rm:.1f} ± {rm_se:.1f}" if len(rs) > 1 else f"{spl:.3f} / {rm:.1f}"
            row.append(f"**{cell}**" if spl == best[e] else cell)
        lines.append(f"| {variant} | {len(rs)} | " + " | ".join(row) + " |")
    return lines


def per_seed(res: dict, envs: list[str]) -> list[str]:
    lines = ["| run | steps | wall (s) | " + " | ".join(f"{e} SR / SPL" for e in envs) + " |",
             "|---|---|---|" + "---|" * len(envs)]
    for name, r in res["runs"].items():
        wall = f"{r['wall_s']:.0f}" if r.get("wall_s") else "–"
        lines.append(f"| {name} | {r['steps']} | {wall} | " + " | ".join(
            f"{r['cells'][e]['success']['mean']:.2f} / {r['cells'][e]['spl']['mean']:.3f}" for e in envs) + " |")
    return lines


def config_differences(res: dict) -> list[str]:
    """The training-config keys whose values differ between the runs (from each run's config.json), per variant:
    so a table says exactly how its rows were trained apart from the variant itself."""
    configs = {}
    for name, r in res["runs"].items():
        f = Path(r["dir"]) / "config.json"
        if f.is_file():  # as the run was trained: keys it predates at their earlier values, the rest at defaults
            configs[name] = flat_keys(to_dict(load_saved(json.loads(f.read_text()))))
    keys = sorted({k for c in configs.values() for k in c} - {"seed", "variant"})
    differing = [k for k in keys if len({json.dumps(c.get(k)) for c in configs.values()}) > 1]
    if not differing:
        return ["Training configs: identical across runs apart from the variant and the seed."]
    lines = ["Training-config keys that differ between runs (apart from the variant and the seed):", "",
             "| variant | " + " | ".join(f"`{k}`" for k in differing) + " |", "|---|" + "---|" * len(differing)]
    seen = set()
    for name, c in configs.items():
        row = f"| {res['runs'][name]['variant']} | " + " | ".join(json.dumps(c.get(k)) for k in differing) + " |"
        if row not in seen:
            seen.add(row)
            lines.append(row)
    return lines


def write_report(res: dict, args: argparse.Namespace, commit: str, argv: list[str]) -> None:
    with_learned_mean(res)
    args.report.mkdir(parents=True, exist_ok=True)
    meta = {"commit": commit, "machine": describe(), "command": "python bench/claim.py " + " ".join(argv),
            "preset": args.preset, "episodes": args.episodes, "eval_seeds": args.eval_seeds, "steps": args.steps}
    (args.report / "claim.json").write_text(json.dumps({**meta, **res}, indent=1))
    learned = learned_columns(res)
    decoys = sorted(k for k in next(iter(res["runs"].values()))["cells"] if k.startswith("PVCgoal_learned@"))
    heldout = args.setting.selection == "best"
    first = next(iter(res["runs"].values()))["cells"]
    table1 = ["clean"] + (["seen_clean"] if heldout and "seen_clean" in first else [])  # not with --no-seen
    table2 = [e for e in ("PVC_random", "PVC_learned") if e in first]
    where = ("test split of the held-out preset (6 houses no run trained or selected in; all "
             f"{args.episodes} episodes) × {args.eval_seeds} evaluation seeds per cell (sampled actions), the best "
             "validation checkpoint of each run (`checkpoints/best.pt`: clean SPL on the 208 episodes of the 4 "
             f"validation houses; shipped in {args.ship}); `seen_clean` = the same checkpoint on {args.episodes} "
             "training-house episodes (spread over the 14 training houses)" if heldout else
             f"test split, {args.episodes} episodes × {args.eval_seeds} evaluation seeds per cell (sampled "
             f"actions), final checkpoints (shipped in {args.ship})")
    lines = [f"Commit `{commit}`; `{meta['command']}`; {args.steps} env steps per run (`saavn up --preset "
             f"{args.preset} --workers 2`, synchronous pacing); {where}.", "",
             f"Machine: {meta['machine']}", "",
             "Cells: SPL / R_mean, mean ± s.e. over training seeds; best SPL per column in bold. " + learned_text(args),
             "", "Clean (Table 1):", "", *matrix(res, table1), "",
             *(["Attacked (Table 2: the random attacker and the learned ones):", "", *matrix(res, table2), ""]
               if table2 else []),
             *(["Against each SAAVN seed's learned attacker:", "", *matrix(res, learned), ""] if learned else [])]
    if decoys:
        lines += ["Against the goal-sound decoy attacker (SAAVN:PVC trained with `env.attacker.cat_pool=heard+goal`):",
                  "", *matrix(res, decoys), ""]
    if heldout:
        lines += ["Best validation checkpoint per run:", "", *best_versions(res), ""]
    lines += ["Per run (SR / SPL):", "", *per_seed(res, table1 + table2), "", *config_differences(res)]
    if res.get("missing"):
        lines += ["", f"Not trained to {args.steps} steps, left out: {', '.join(res['missing'])}."]
    (args.report / "claim.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    from bench.report_figures import claim_runs, draw, title_for

    runs = claim_runs({**meta, **res})
    draw(runs, args.report, title_for({**meta, **res}, runs))


def learned_text(args: argparse.Namespace) -> str:
    """What the PVC_learned column holds: every attacker seed's mean, or each run's own seed's (--own-attacker)."""
    label = getattr(args, "learned_label", "SAAVN:PVC")
    if getattr(args, "own_attacker", False):
        return (f"PVC_learned = each run against the learned attacker of the {label} run of its own training seed "
                "(`saavn eval --attacker-from`; the column PVC_learned@own).")
    return (f"PVC_learned = the mean over the {label} seeds' learned attackers (each run faces every one of them via "
            "`saavn eval --attacker-from`).")


def best_versions(res: dict) -> list[str]:
    lines = ["| run | trained to (steps) | best val version | at step | val SR / SPL |", "|---|---|---|---|---|"]
    for name, r in res["runs"].items():
        b = r.get("best") or {}
        lines.append(f"| {name} | {r['steps']} | {b.get('version', '–')} | {b.get('steps', '–')} | "
                     + (f"{b['success']:.2f} / {b['spl']:.3f}" if b else "–") + " |")
    return lines
