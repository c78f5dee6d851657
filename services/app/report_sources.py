"""What ``saavn report`` knows about one run directory: its variant and seed, its learning curve, the checkpoint to
evaluate and the evaluation numbers already on disk.

Numbers come, in this order, from the first source a run has:

1. a ``saavn eval --out`` report (``eval.json`` with an ``envs`` list) in the run directory, ``RUN/eval/`` or one
   folder below either (``saavn report --evaluate`` fills this from a fresh evaluation instead);
2. the evaluator service's rows (``RUN/eval/results.jsonl``, a ``saavn up`` run): the run config's eval split when
   it has rows there (else the most evaluated split), at the best validation version (``eval/best.json``) when that
   version was scored on it, else the newest version;
3. the local trainer's final evaluation (``RUN/eval.json``: ``clean``, ``attacked_random``, ``attacked_own`` and
   their ``random_*`` baselines).

Every cell is an :class:`~.eval_results.ResultRow`, so the tables reuse :func:`.eval_table.cell`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from saavn_common.errors import UserError
from saavn_common.config import flat_keys
from saavn_common.rl.curve import read_curve
from saavn_common.evaluation.results import BASELINE, ResultRow, ResultsStore


@dataclass
class RunResults:
    run_dir: Path
    variant: str
    seed: int
    steps: int
    eval_split: str
    checkpoint: Path
    """checkpoints/best.pt when present (the paper's validation-selected checkpoint), else the last one."""
    curve: list[dict] = field(default_factory=list)
    cells: dict[str, ResultRow] = field(default_factory=dict)
    """env name -> the trained agent's numbers."""
    random: dict[str, ResultRow] = field(default_factory=dict)
    """env name -> the random baseline's numbers (where the source has them)."""
    source: str = "none"
    config: dict = field(default_factory=dict)
    """the run config (what :func:`distinguish` compares)."""

    @property
    def label(self) -> str:
        return f"{self.variant} seed {self.seed}"


def _last_checkpoint(run: Path) -> Path | None:
    best = run / "checkpoints" / "best.pt"
    if best.is_file():
        return best
    if (run / "checkpoint.pt").is_file():
        return run / "checkpoint.pt"
    kept = sorted((run / "checkpoints").glob("v*.pt"), key=lambda p: int(p.stem[1:]) if p.stem[1:].isdigit() else -1)
    return kept[-1] if kept else None


def _row(agg: dict, env: str, split: str, variant: str, steps: int, episodes: int | None = None) -> ResultRow:
    if episodes is not None:
        agg = {**agg, "episodes": {"n": episodes}}
    return ResultRow.from_aggregate(agg, run_id="report", policy_version=0, split=split, env=env, variant=variant,
                                    steps=steps)


def _eval_reports(run: Path) -> list[Path]:
    """``saavn eval --out`` reports in and just below the run directory, newest first."""
    found = []
    for d in (run, run / "eval"):
        found += [d / "eval.json", *d.glob("*/eval.json")]
    out = []
    for p in found:
        try:
            if p.is_file() and isinstance(json.loads(p.read_text()).get("envs"), list):
                out.append(p)
        except (OSError, ValueError, AttributeError):
            continue
    return sorted(set(out), key=lambda p: -p.stat().st_mtime)


def fill_from_eval_report(res: RunResults, rep: dict, where: str) -> None:
    """Cells from a ``saavn eval`` report dict (what :func:`.eval_tool.run` returns or ``eval.json`` holds)."""
    split, steps = str(rep.get("split", "")), int(rep.get("steps", -1) or -1)
    for e in rep["envs"]:
        for who, pol in e.get("policies", {}).items():
            m = {k: {"mean": (math.nan if v["mean"] is None else v["mean"]),
                     "se": (math.nan if v["se"] is None else v["se"])} for k, v in pol["metrics"].items()}
            agent = who == "agent"
            row = _row(m, e["env"], split, res.variant if agent else BASELINE, steps if agent else -1,
                       int(e["episodes"]))
            (res.cells if who == "agent" else res.random)[e["env"]] = row
    res.source = where


def _fill_from_results(res: RunResults, store: ResultsStore, run: Path) -> None:
    rows = store.rows
    splits = sorted({r.split for r in rows}, key=lambda s: (s != res.eval_split, -sum(r.split == s for r in rows)))
    split = splits[0]
    trained = [r for r in rows if r.split == split and r.variant != BASELINE]
    best = None
    try:
        best = int(json.loads((run / "eval" / "best.json").read_text())["version"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    versions = {r.policy_version for r in trained}
    version = best if best in versions else max(versions, default=None)
    for r in sorted(rows, key=lambda r: r.time):  # a re-evaluation replaces the older cell
        if r.split != split:
            continue
        if r.variant == BASELINE:
            res.random[r.env] = r
        elif r.policy_version == version:
            res.cells[r.env] = r
            res.steps = max(res.steps, r.steps)
    where = f"evaluator results ({run / 'eval' / 'results.jsonl'}, {split}"
    if version is None:
        res.source = f"{where}: only the random baseline so far, no trained version evaluated yet)"
        return
    which = "best validation" if version == best and best is not None else "newest"
    res.source = f"{where}, {which} version v{version})"


def _fill_from_local(res: RunResults, path: Path) -> None:
    data = json.loads(path.read_text())
    for name, agg in data.items():
        if isinstance(agg, dict) and "spl" in agg:
            who, env = (BASELINE, name.removeprefix("random_")) if name.startswith("random_") else (res.variant, name)
            row = _row(agg, env, res.eval_split, who, res.steps if who != BASELINE else -1)
            (res.random if who == BASELINE else res.cells)[env] = row
    res.source = f"local trainer's final evaluation ({path})"


def load_checkpoint_run(path: Path) -> RunResults:
    """A shipped checkpoint file as a run without a directory (no curve, no numbers until ``--evaluate``): its
    variant, seed, eval split and steps come from the run config it carries."""
    import torch

    from saavn_common.rl.checkpoint import read_checkpoint

    st = read_checkpoint(path, torch.device("cpu"))
    cfg = st.get("config")
    try:
        variant, seed = variant_label(cfg), int(cfg.get("seed", 0))
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path}: the checkpoint holds no run config (variant, seed): pass its run directory") from None
    steps = int(st.get("step", -1) or -1)
    res = RunResults(path, variant, seed, steps, str(cfg.get("eval_split", "")), path, config=cfg)
    res.source = f"checkpoint {path.name} (no numbers: pass --evaluate)"
    return res


def variant_label(cfg: dict) -> str:
    """The run's variant; a run whose agent started as a trained agent's (``init_agent``) is its own group, not
    averaged with the runs of that variant trained from initialisation."""
    variant = str(cfg["variant"])
    return f"{variant} (from a trained agent)" if cfg.get("init_agent") else variant


# keys that differ between the seeds of one recipe: never what sets two groups of runs apart
PER_RUN_KEYS = {"seed", "init_agent", "run_id", "device"}


def distinguish(runs: list[RunResults]) -> None:
    """Runs of one variant whose configs differ in more than their seed (e.g. ``ppo.lr``) are separate groups: the
    differing keys join the variant's name (``saavn:PVC (from a trained agent), ppo.lr=0.00025``), so no curve
    averages two recipes."""
    by_variant: dict[str, list[RunResults]] = {}
    for r in runs:
        by_variant.setdefault(r.variant, []).append(r)
    for group in by_variant.values():
        flats = [flat_keys(r.config) for r in group]
        keys = sorted({k for f in flats for k in f if k not in PER_RUN_KEYS
                       and len({json.dumps(g.get(k), sort_keys=True) for g in flats}) > 1})
        for r, f in zip(group, flats):
            if keys:
                r.variant += ", " + ", ".join(f"{k}={f.get(k)}" for k in keys)


def load_run(path: str | Path) -> RunResults:
    """A run directory's results (or a checkpoint file's, :func:`load_checkpoint_run`); a directory without a run
    config and checkpoint is a one-line UserError."""
    run = Path(path)
    if run.is_file() and run.suffix == ".pt":
        return load_checkpoint_run(run)
    cfg_path = run / "config.json"
    if not run.is_dir() or not cfg_path.is_file():
        raise UserError(f"{run} is not a run directory (no config.json: make one with `saavn train --local --out "
                        f"{run}` or `saavn up`)")
    try:
        cfg = json.loads(cfg_path.read_text())
        variant, seed = variant_label(cfg), int(cfg.get("seed", 0))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{cfg_path}: not a saavn run config ({exc})") from None
    ckpt = _last_checkpoint(run)
    if ckpt is None:
        raise UserError(f"{run} is not a finished run directory (no checkpoint.pt or checkpoints/*.pt)")
    res = RunResults(run, variant, seed, -1, str(cfg.get("eval_split", "")), ckpt, curve=read_curve(run), config=cfg)
    if res.curve:
        res.steps = int(res.curve[-1].get("step", -1))
    reports = _eval_reports(run)
    store = ResultsStore(run / "eval") if (run / "eval" / "results.jsonl").is_file() else None
    if reports:
        fill_from_eval_report(res, json.loads(reports[0].read_text()), f"saavn eval report ({reports[0]})")
    elif store is not None and store.rows:
        _fill_from_results(res, store, run)
    elif (run / "eval.json").is_file():
        _fill_from_local(res, run / "eval.json")
    return res
