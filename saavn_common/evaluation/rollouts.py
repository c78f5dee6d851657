"""Scoring a policy: episodes of a split (sequential, cycled), clean or attacked, aggregated into the paper's
metrics. Used by the local trainer's final evaluation, the evaluator service, ``saavn env rollout`` and
:mod:`.run_eval`."""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch

from saavn_common.env.config import EnvConfig
from saavn_common.env.metrics import aggregate
from saavn_common.errors import ConfigError
from saavn_common.rl.actor import RolloutActor
from saavn_common.rl.networks import AgentNet, AttackerPolicy


def spread_source(data, split: str, episodes: int):
    """The split's episodes as an EnvSource; fewer wanted than it holds: ``episodes`` of them spread evenly over it
    (a split is stored scene by scene, so its first N would all come from its first scenes)."""
    from saavn_common.env.sim import EnvSource

    src = data if isinstance(data, EnvSource) else EnvSource.from_data(data, split)
    n = len(src.episodes)
    if 0 < episodes < n:
        src = dataclasses.replace(src, episodes=[src.episodes[i * n // episodes] for i in range(episodes)],
                                  ready_episodes={})
    return src


def evaluate(data, split: str, env_cfg: EnvConfig, agent: AgentNet | None, attacker: AttackerPolicy | None,
             episodes: int, num_envs: int, seed: int, device: torch.device, deterministic: bool = False,
             observer=None, progress: Callable[[int, int], None] | None = None) -> dict:
    """Run ``episodes`` episodes of ``split`` (sequential order; spread evenly over a larger split, cycled over a
    smaller one) → aggregated metrics.

    ``agent=None`` evaluates the random baseline (perfect stopping). ``attacker`` drives the learned heads of
    ``env_cfg.attacker`` (fix/random heads are played by the environment). ``observer`` (optional) sees the
    episodes as they are played, e.g. to record some of them: ``observer.reset(venv)`` once after the reset and
    ``observer.step(venv, action, reward, done, info)`` after every vector step (an exception it raises aborts).
    ``progress(done, total)`` (optional) is called whenever an episode counted in the result has finished.
    """
    from saavn_common.env.random_policy import RandomPolicy
    from saavn_common.env.rir_index import RirSpectraIndex
    from saavn_common.env.vector import VectorEnv

    cfg = dataclasses.replace(env_cfg, episode_order="sequential")
    # the tree's RIR spectra index when `saavn env rir-index` made one (VectorEnv cannot find it from the episode
    # subset's EnvSource, which has no root); observations are bit-identical with or without it
    venv = VectorEnv(spread_source(data, split, episodes), None, num_envs, cfg, seed=seed,
                     rir_index=RirSpectraIndex.for_data(data))
    K = venv.num_envs  # a split smaller than ``episodes`` is cycled (sequential order), like repeated evaluation runs
    quota = [len(range(k, episodes, K)) for k in range(K)]
    got: list[list[dict]] = [[] for _ in range(K)]
    needs_attacker = bool(venv.num_attackers) and any(venv.learned_heads)
    if needs_attacker and attacker is None:
        raise ConfigError("evaluation env has learned attacker heads but no attacker network was given")
    if needs_attacker:
        attacker.set_category_mask(venv.cat_allowed)  # type: ignore[union-attr]
    actor = RolloutActor(venv, agent, attacker if needs_attacker else None, device)
    actor.restart()
    rnd = RandomPolicy(seed) if agent is None else None
    if observer is not None:
        observer.reset(venv)
    while any(len(g) < q for g, q in zip(got, quota)):
        s = actor.step(deterministic, random_policy=rnd)
        if observer is not None:
            observer.step(venv, s["action"], s["reward"], s["done"], s["info"])
        for e in s["info"]["episodes"]:
            k = int(e["env"])
            if len(got[k]) < quota[k]:
                got[k].append(e)
                if progress is not None:
                    progress(sum(map(len, got)), episodes)
    venv.close()
    return aggregate([e for g in got for e in g])
