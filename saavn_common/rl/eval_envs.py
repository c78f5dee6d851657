"""Evaluation environments by name, in the paper's notation (Sec. 4 'Metrics and symbols', Table 2).

``clean``        no attacker
``X_fix``        X ⊆ {P, V, C}: the heads in X play their fixed policy (P: a constant motion after a random start;
                 V, C: the constant volume / category of the run's attacker config); unnamed heads are fixed too
``X_random``     the heads in X play uniformly at random; unnamed heads are fixed (notation (3): ``X`` = ``X, Y_fix``)
``learned``      the current version's learned attacker heads (the run's variant; its other heads as in training)

So ``P_fix`` = ``PVC_fix`` (everything fixed), ``P_random`` moves at random with the fixed volume/category, and
``PVC_random`` is the fully random attacker of the paper's (PVC)_random column.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

from ..env.config import EnvConfig
from ..errors import ConfigError
from .variants import HEAD_LETTERS, Variant

DEFAULT_ENVS = ("clean", "P_fix", "P_random", "V_random", "C_random", "PVC_random", "learned")
LEARNED = "learned"
_NAME = re.compile(r"([PVC]{1,3})_(fix|random)")


@dataclass(frozen=True)
class EvalEnv:
    name: str
    cfg: EnvConfig
    uses_attacker_net: bool = False
    """the learned heads come from the attacker network (only the 'learned' env)."""


def parse_env_names(text: str | list[str] | tuple[str, ...]) -> list[str]:
    """'clean,P_random,learned' → the validated list (order kept, duplicates dropped)."""
    items = text.split(",") if isinstance(text, str) else list(text)
    names: list[str] = []
    for raw in (i.strip() for i in items):
        if not raw:
            continue
        if raw not in ("clean", LEARNED):
            m = _NAME.fullmatch(raw)
            if m is None or len(set(m.group(1))) != len(m.group(1)):
                raise ConfigError(f"--envs: unknown evaluation env {raw!r} (known: clean, learned, X_fix, X_random "
                                  "with X a subset of P, V, C, e.g. P_random, PVC_random)")
        if raw not in names:
            names.append(raw)
    if not names:
        raise ConfigError("--envs: name at least one evaluation env (e.g. clean,PVC_random)")
    return names


def env_config(name: str, base: EnvConfig, variant: Variant, num_attackers: int) -> EnvConfig | None:
    """The EnvConfig of one named evaluation env, or None when it does not apply ('learned' for a variant
    without learned heads). ``base`` is the run's env config: rewards, sensors and the attacker's fixed values."""
    base = dataclasses.replace(base, episode_order="sequential")
    n = max(1, num_attackers)
    if name == "clean":
        return dataclasses.replace(base, num_attackers=0)
    if name == LEARNED:
        if not variant.learned_heads:
            return None
        return variant.env_config(base, n)
    m = _NAME.fullmatch(name)
    if m is None:
        raise ConfigError(f"unknown evaluation env {name!r}")
    letters, mode = m.groups()
    heads = {h: "fix" for h in HEAD_LETTERS.values()}
    for c in letters:
        heads[HEAD_LETTERS[c]] = mode
    # the fixed values (vol_fix, cat_fix) follow the variant where it names them (SAAVN:P,V=0.1,C=person6)
    attacker = variant.attacker_config(base.attacker) if variant.heads else base.attacker
    attacker = dataclasses.replace(attacker, **heads)
    return dataclasses.replace(base, num_attackers=n, attacker=attacker)


def resolve(names: list[str], base: EnvConfig, variant: Variant, num_attackers: int) -> list[EvalEnv]:
    out = []
    for name in names:
        cfg = env_config(name, base, variant, num_attackers)
        if cfg is not None:
            out.append(EvalEnv(name, cfg, uses_attacker_net=name == LEARNED))
    return out


def column_label(name: str, variant: Variant | None = None) -> str:
    """Table header: 'learned' shows which heads the attacker learned (the paper's P / V / C / PVC columns)."""
    if name == LEARNED and variant is not None and variant.learned_heads:
        inv = {v: k for k, v in HEAD_LETTERS.items()}
        return "learned " + "".join(inv[h] for h in variant.learned_heads)
    return name
