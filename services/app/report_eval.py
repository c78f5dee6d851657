"""``saavn report --evaluate`` and the trajectory maps: the ``saavn eval`` machinery (:mod:`.eval_tool`) on each
run's best (else last) checkpoint, and a few recorded test episodes through ``evaluate``'s observer hook."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from saavn_common.errors import UserError
from saavn_common.evaluation import output as eval_output
from saavn_common.evaluation.tool import Request, _pick_envs, build_agent, build_attacker, load_source, run
from services.app.report_sources import RunResults, fill_from_eval_report

log = logging.getLogger(__name__)

SWEEP_VALUES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


@dataclass
class EvalPlan:
    data_root: Path
    split: str | None = None
    envs: list[str] | None = None
    """None: clean and the Table 2 columns (the *_learned ones where an attacker is available)."""
    sweep: str | None = None
    """base env of the V sweep (e.g. PVC_fix, P_learned): adds base[V=0.1] … base[V=0.9]."""
    episodes: int = 20
    seeds: int = 1
    num_envs: int = 2
    attacker_from: Path | None = None
    device: str = "auto"


def sweep_envs(base: str) -> list[str]:
    return [f"{base}[V={v:g}]" for v in SWEEP_VALUES]


def evaluate_runs(runs: list[RunResults], plan: EvalPlan, out: Path) -> None:
    """Replace each run's cells by a fresh evaluation (the random baseline once, with the first run); every run's
    ``saavn eval`` files go to ``out/evals/<run>/``."""
    for i, res in enumerate(runs):
        req = Request(checkpoint=res.checkpoint, data_root=plan.data_root, split=plan.split, envs=plan.envs,
                      attacker_from=plan.attacker_from, episodes=plan.episodes, seeds=plan.seeds,
                      num_envs=plan.num_envs, device=plan.device, random_baseline=i == 0)
        log.info("evaluating %s (%s)", res.label, res.checkpoint)
        rep = run(req)
        if plan.sweep:
            req.envs = sweep_envs(plan.sweep)
            rep["envs"] += run(req)["envs"]
        dest = out / "evals" / f"{i:02d}_{res.run_dir.name}"
        eval_output.write(rep, dest)
        res.cells.clear()
        res.random.clear()
        fill_from_eval_report(res, rep, f"saavn report --evaluate ({dest / 'eval.json'}, {res.checkpoint.name})")


def default_attacked_env(has_attacker: bool) -> str:
    return "PVC_learned" if has_attacker else "PVC_random"


def record_pairs(res: RunResults, plan: EvalPlan, episodes: int, attacked: str | None) -> list[tuple]:
    """[(clean (EpisodeRecord, scene dict), attacked (..))] of the first ``episodes`` episodes of the split, the
    same start/goal pairs in both envs (sequential order, same seed)."""
    from saavn_common.evaluation.episode_sampler import EpisodeSampler

    from saavn_common.bus.recording import scene_record
    from saavn_common.data import SoundSpacesData
    from saavn_common.device import resolve_device
    from saavn_common.evaluation.rollouts import evaluate

    device = resolve_device(plan.device)
    src = load_source(res.checkpoint, device)
    att_src = load_source(plan.attacker_from, device) if plan.attacker_from is not None else src
    if not plan.data_root.is_dir():
        raise UserError(f"data root {plan.data_root} does not exist (pass --data-root)")
    data = SoundSpacesData(plan.data_root, src.cfg.dataset)
    split = plan.split or src.cfg.eval_split
    name = attacked or default_attacked_env(att_src.has_attacker)
    req = Request(checkpoint=res.checkpoint, data_root=plan.data_root, envs=["clean", name])
    envs, _ = _pick_envs(req, src, att_src, data.sounds)
    agent = build_agent(src, data, split, device)
    attacker = build_attacker(att_src, src.cfg.env, data, split, device) if envs[1].uses_attacker_net else None
    got = []
    for env in envs:
        sampler = EpisodeSampler(env.name, split, int(src.state.get("version", src.state.get("update", 0))), episodes)
        torch.manual_seed(1)
        with torch.no_grad():
            evaluate(data, split, env.cfg, agent, attacker if env.uses_attacker_net else None, episodes,
                     min(episodes, plan.num_envs), 1, device, observer=sampler)
        got.append({ep.episode_id: (ep, scene_record(scene)) for ep, scene in sampler.records})
    return [(got[0][k], got[1][k]) for k in got[0] if k in got[1]]
