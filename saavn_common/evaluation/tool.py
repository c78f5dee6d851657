"""``saavn eval``: one checkpoint's agent scored in the protocol's environments (:mod:`.eval_envs`), over N
episodes × K seeds, against its own learned attacker or another run's (``--attacker-from``).

Any saavn checkpoint loads: a run directory's ``checkpoint.pt`` (local trainer or distributed learner) and the
evaluator's ``checkpoints/best.pt``; the run config comes from the checkpoint's ``config`` (else the ``config.json``
of its run directory). Every seed plays the same N episodes of the split (spread evenly over it; sequential order); the seeds change
the attacker's random start and random heads and the policy's sampled actions. Identical environments (P_fix and
PVC_fix, say) are played once and reported under each name.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from saavn_common import config as cfgmod
from saavn_common.env.metrics import METRICS
from saavn_common.errors import ConfigError, UserError
from saavn_common.evaluation import envs as envmod
from saavn_common.evaluation import suites as eval_suites
from saavn_common.rl.checkpoint import read_checkpoint
from saavn_common.rl.networks import AgentNet, AttackerPolicy
from saavn_common.rl.variants import Variant, parse_variant

log = logging.getLogger(__name__)

RANDOM = "random"
"""policy label of the random-baseline rows (uniform motion, perfect stopping: the paper's 'Random')."""


@dataclass
class Source:
    """A checkpoint and the run configuration it was trained with."""

    path: Path
    state: dict
    cfg: object
    """TrainConfig (local run) or ClusterConfig (distributed run)."""
    variant: Variant
    steps: int
    """environment steps trained (-1 unknown)."""

    @property
    def has_attacker(self) -> bool:
        return self.state.get("attacker") is not None and bool(self.variant.learned_heads)


def _config_dict(path: Path, st: dict) -> dict:
    raw = st.get("config")
    if isinstance(raw, dict) and raw:
        return raw
    # older checkpoints without a config: the run directory's config.json (RUN/checkpoint.pt, RUN/checkpoints/x.pt)
    for run_dir in (path.parent, path.parent.parent):
        try:
            return json.loads((run_dir / "config.json").read_text())
        except (OSError, ValueError):
            continue
    raise UserError(f"{path}: the checkpoint holds no run config and no config.json sits in its run directory")


def load_source(path: str | Path, device: torch.device) -> Source:
    """Read a checkpoint (one-line UserError when missing or not a saavn checkpoint) and its run config."""
    from saavn_common.run_config import ClusterConfig, TrainConfig, saved_config

    path = Path(path)
    if not path.is_file():
        raise UserError(f"no checkpoint at {path} (a run directory's checkpoint.pt or checkpoints/best.pt)")
    st = read_checkpoint(path, device)
    raw = _config_dict(path, st)
    try:
        cfg = cfgmod.from_dict(ClusterConfig if "dist" in raw else TrainConfig, saved_config(raw))
    except ConfigError as exc:
        raise UserError(f"{path}: its run config does not load ({exc})") from None
    steps = st.get("step", (st.get("best") or {}).get("steps", -1))
    return Source(path, st, cfg, parse_variant(cfg.variant), int(steps) if steps is not None else -1)


def _load_into(net: torch.nn.Module, state: dict, what: str) -> None:
    try:
        net.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as exc:
        detail = " ".join(str(exc).split())
        raise UserError(f"{what} does not fit the network built from its run config and this data (another "
                        f"architecture, sensors or sound bank): {detail[:240]}") from None


def build_agent(src: Source, data, split: str, device: torch.device) -> AgentNet:
    from saavn_common.rl.parts import RunParts

    clean, _ = envmod.protocol_env("clean", src.cfg.env, 0)
    parts = RunParts.build(src.cfg, data, device, split=split, seed=0, env_cfg=clean)  # no attacker: clean env
    parts.close_env()
    _load_into(parts.agent, src.state["agent"], f"the agent of {src.path}")
    return parts.agent.eval()


def build_attacker(src: Source, agent_env, data, split: str, device: torch.device) -> AttackerPolicy:
    """The learned attacker of ``src``, for observations of the agent's env (``agent_env``: the agent run's
    EnvConfig: sensors) and this data's sound bank. Not :class:`~.parts.RunParts`: the env mixes two runs (the
    agent's sensors, the attacker's heads), and only the attacker network is wanted."""
    from saavn_common.env.vector import VectorEnv

    if not src.has_attacker:
        raise UserError(f"{src.path}: variant {src.variant.name} has no learned attacker (the *_learned envs need one "
                        "from a SAAVN or IDL run: --attacker-from RUN_DIR/checkpoint.pt)")
    n = src.cfg.num_attackers
    # the agent run's sensors, the attacker run's head shapes (its category head and volume slides)
    cfg, _ = envmod.protocol_env("PVC_learned", dataclasses.replace(agent_env, attacker=src.cfg.env.attacker), n)
    probe = VectorEnv(data, split, 1, cfg, seed=0)
    attacker = AttackerPolicy(probe.obs_spec, src.cfg.model, probe.head_sizes, n).to(device)
    probe.close()
    _load_into(attacker, src.state["attacker"], f"the attacker of {src.path}")
    return attacker.eval()


@dataclass
class Request:
    checkpoint: Path
    data_root: Path
    split: str | None = None
    """default: the checkpoint's eval_split."""
    envs: list[str] | None = None
    """None: every protocol env (inapplicable *_learned ones skipped); a list: each must apply."""
    attacker_from: Path | None = None
    episodes: int = 100
    seeds: int = 5
    seed: int = 1
    """first seed; seeds seed .. seed + K − 1."""
    num_envs: int = 4
    num_attackers: int = 1
    """attackers in the fix / random envs (the learned envs: as many as the attacker network has)."""
    dataset: str | None = None
    device: str = "auto"
    deterministic: bool = False
    random_baseline: bool = False
    protocol: envmod.Protocol = field(default_factory=envmod.Protocol)


def _combine(per_seed: list[dict], key: str) -> dict[str, float]:
    """Mean, s.e. over seeds (of the per-seed means) and s.e. over all episodes pooled, from aggregate() dicts."""
    ns = [int(a["episodes"]["n"]) for a in per_seed]
    ms = [float(a[key]["mean"]) for a in per_seed]
    ses = [float(a[key]["se"]) for a in per_seed]
    N = sum(ns)
    mean = sum(n * m for n, m in zip(ns, ms)) / N if N else math.nan
    K = len(ms)
    se_seeds = math.sqrt(sum((m - mean) ** 2 for m in ms) / (K - 1) / K) if K > 1 else math.nan
    # pooled: within-seed sums of squares (se² n (n − 1)) plus the between-seed part
    ss = sum(se * se * n * (n - 1) for n, se in zip(ns, ses)) + sum(n * (m - mean) ** 2 for n, m in zip(ns, ms))
    se_eps = math.sqrt(ss / (N - 1) / N) if N > 1 else 0.0
    return {"mean": mean, "se": se_seeds if K > 1 else se_eps, "se_seeds": se_seeds, "se_episodes": se_eps}


def _pick_envs(req: Request, agent_src: Source, att_src: Source | None, sounds) -> tuple[list[envmod.EvalEnv], list[str]]:
    names = envmod.parse_env_names(req.envs) if req.envs is not None else list(envmod.PROTOCOL_ENVS)
    base = agent_src.cfg.env
    variant = att_src.variant if att_src is not None and att_src.has_attacker else None
    envs, skipped = [], []
    for name in names:
        learned = name == envmod.LEARNED or bool(envmod.learned_letters(name))
        n = att_src.cfg.num_attackers if learned and variant is not None else req.num_attackers
        # a learned attacker keeps its own run's action spaces (head shapes: protocol_env reads them from
        # base.attacker), and legacy 'learned' its own training setting too, on the agent's sensors
        b = base if not learned or att_src is None else dataclasses.replace(base, attacker=att_src.cfg.env.attacker)
        got = envmod.resolve([name], b, variant, n, req.protocol, sounds)
        if got:
            envs.append(got[0])
            continue
        who = f"{att_src.path} (variant {att_src.variant.name})" if att_src is not None else "no attacker checkpoint"
        need = "".join("PVC"[("pos", "vol", "cat").index(h)] for h in envmod.learned_letters(name)) or "any head"
        if req.envs is not None and not eval_suites.optional(name):  # a suite's member is skipped, like a default
            raise UserError(f"--envs {name}: needs an attacker that learned {need}; {who} has none — pass "
                            "--attacker-from RUN_DIR/checkpoint.pt of a run that learned it")
        skipped.append(name)
    if not envs:
        raise UserError("--envs: none of the named evaluation envs applies (the *_learned ones need --attacker-from)")
    return envs, skipped


def _progress_line(what: str, every_s: float = 60.0) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` for evaluate() that logs ``what: done/total episodes`` at most every ``every_s``
    (a 1 020-episode cell plays for 10-50 minutes on 2 cores; without it nothing says how far it is)."""
    last = [time.monotonic()]

    def tell(done: int, total: int) -> None:
        if time.monotonic() - last[0] >= every_s:
            last[0] = time.monotonic()
            log.info("%s: %d/%d episodes", what, done, total)

    return tell


def _play(env: envmod.EvalEnv, seeds: list[int], req: Request, data, split: str, agent, attacker, device
          ) -> dict[str, list]:
    """Per-seed aggregates of the agent (and the random baseline when asked) in one env."""
    from saavn_common.evaluation.rollouts import evaluate

    res: dict[str, list] = {"agent": [], RANDOM: []}
    att = attacker if env.uses_attacker_net else None
    for i, s in enumerate(seeds):
        torch.manual_seed(s)  # the policy samples its actions: the same draws for every checkpoint and rerun
        t0, tell = time.monotonic(), _progress_line(f"{env.name} seed {s} ({i + 1}/{len(seeds)})")
        with torch.no_grad():
            res["agent"].append(evaluate(data, split, env.cfg, agent, att, req.episodes, req.num_envs, s, device,
                                         req.deterministic, progress=tell))
            if req.random_baseline:
                res[RANDOM].append(evaluate(data, split, env.cfg, None, att, req.episodes, req.num_envs, s, device))
        got = res["agent"][-1]
        log.info("%s seed %d (%d/%d): SPL %.3f, SR %.3f over %d episodes in %.0f s", env.name, s, i + 1, len(seeds),
                 got["spl"]["mean"], got["success"]["mean"], got["episodes"]["n"], time.monotonic() - t0)
    log.info("%-12s SPL %.3f (%d seeds)", env.name, _combine(res["agent"], "spl")["mean"], len(seeds))
    return res


def _score(envs: list[envmod.EvalEnv], seeds: list[int], req: Request, data, split: str, agent, attacker, device
           ) -> list[dict]:
    """One report entry per env; identical environments are played once (env_key) and reported under each name."""
    done: dict[str, tuple[str, dict]] = {}
    entries = []
    for env in envs:
        key = envmod.env_key(env)
        if key not in done:
            done[key] = (env.name, _play(env, seeds, req, data, split, agent, attacker, device))
        first, res = done[key]
        entry = {"env": env.name, "attacker": env.description, "same_as": None if first == env.name else first,
                 "episodes": sum(int(a["episodes"]["n"]) for a in res["agent"]), "policies": {}}
        for who in ("agent", RANDOM):
            if res[who]:
                entry["policies"][who] = {
                    "metrics": {m: _combine(res[who], m) for m in (*METRICS, "length", "collisions")},
                    "per_seed": [{"seed": s, **{m: float(a[m]["mean"]) for m in METRICS}}
                                 for s, a in zip(seeds, res[who])]}
        entries.append(entry)
    return entries


def run(req: Request) -> dict:
    """Evaluate → the report dict (also what ``--json`` prints): metadata, protocol and one entry per env."""
    from saavn_common.data import SoundSpacesData
    from saavn_common.data.check import scene_relation
    from saavn_common.device import resolve_device

    device = resolve_device(req.device)
    if req.episodes < 1 or req.seeds < 1 or req.num_envs < 1 or not 1 <= req.num_attackers <= 16:
        raise UserError("--episodes, --seeds and --num-envs must be >= 1 and --num-attackers in 1..16")
    agent_src = load_source(req.checkpoint, device)
    att_src = load_source(req.attacker_from, device) if req.attacker_from is not None else agent_src
    root = Path(req.data_root)
    if not root.is_dir():
        raise UserError(f"data root {root} does not exist (saavn data make --preset tiny --out {root})")
    data = SoundSpacesData(root, req.dataset or agent_src.cfg.dataset)
    split = req.split or agent_src.cfg.eval_split
    splits = data.splits()
    if split not in splits:
        raise UserError(f"--split {split!r} is not in {root} ({data.dataset}); has: {', '.join(splits) or 'none'}")
    if req.attacker_from is not None and not att_src.has_attacker:
        raise UserError(f"--attacker-from {att_src.path}: variant {att_src.variant.name} has no learned attacker")
    envs, skipped = _pick_envs(req, agent_src, att_src, data.sounds)
    agent = build_agent(agent_src, data, split, device)
    attacker = None
    if any(e.uses_attacker_net for e in envs):
        attacker = build_attacker(att_src, agent_src.cfg.env, data, split, device)
    seeds = list(range(req.seed, req.seed + req.seeds))
    entries = _score(envs, seeds, req, data, split, agent, attacker, device)
    return {
        "checkpoint": str(agent_src.path), "variant": agent_src.variant.name, "steps": agent_src.steps,
        "attacker_from": str(att_src.path) if attacker is not None else None,
        "attacker_variant": att_src.variant.name if attacker is not None else None,
        "data_root": str(root), "data_versions": (data.manifest or {}).get("versions"), "dataset": data.dataset, "split": split, "episodes": req.episodes, "seeds": seeds,
        "deterministic": req.deterministic, "num_attackers": req.num_attackers,
        "protocol": {**req.protocol.__dict__, "cat_fix": envmod.resolve_cat_fix(req.protocol, data.sounds).cat_fix},
        "scenes": scene_relation(data, agent_src.cfg.train_split, split), "skipped": skipped, "envs": entries,
    }
