"""Training variants by name, in the paper's notation (Sec. 4 'Metrics and symbols').

``random``            the random baseline (nothing is trained; evaluation only)
``avn``               the agent alone in the clean environment (SoundSpaces AV-Nav)
``saavn:X``           X ⊆ {P, V, C} learned jointly with the agent; the other heads fixed (notation (3))
``saavn:P,V=0.1,C=person6``  heads given a value are fixed to it; ``V=random`` / ``P=fix`` set a mode
``idl`` / ``idl:X``   the same game (default PVC) with independent learners updated alternately
``sa-mdp``            the agent alone with a bounded adversarial perturbation of its spectrogram (SA-MDP)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from ..env.config import AttackerConfig, EnvConfig
from ..errors import ConfigError

HEAD_LETTERS = {"P": "pos", "V": "vol", "C": "cat"}
"""the paper's head letters (P = position, V = volume, C = category)."""


@dataclass(frozen=True)
class Variant:
    """A parsed variant: what is trained and the environment it is trained in."""

    name: str
    kind: Literal["random", "avn", "saavn", "idl", "sa-mdp"]
    heads: dict[str, str] = field(default_factory=dict)
    """attacker head modes {pos, vol, cat} → learned | fix | random (empty: no attacker while training)."""
    vol_fix: float | None = None
    cat_fix: str | None = None

    @property
    def has_attacker(self) -> bool:
        return bool(self.heads)

    @property
    def learned_heads(self) -> tuple[str, ...]:
        return tuple(h for h in ("pos", "vol", "cat") if self.heads.get(h) == "learned")

    @property
    def learner_mode(self) -> Literal["joint", "idl"]:
        return "idl" if self.kind == "idl" else "joint"

    @property
    def trains(self) -> bool:
        return self.kind != "random"

    def attacker_config(self, base: AttackerConfig | None = None) -> AttackerConfig:
        """The environment's AttackerConfig for training this variant (head modes and fixed values)."""
        base = base or AttackerConfig()
        if not self.heads:
            return base
        kw: dict[str, object] = dict(self.heads)
        if self.vol_fix is not None:
            kw["vol_fix"] = self.vol_fix
        if self.cat_fix is not None:
            kw["cat_fix"] = self.cat_fix
        return dataclasses.replace(base, **kw)  # type: ignore[arg-type]

    def env_config(self, base: EnvConfig | None = None, num_attackers: int = 1) -> EnvConfig:
        """The training EnvConfig: clean for random/avn/sa-mdp, with ``num_attackers`` attackers otherwise."""
        base = base or EnvConfig()
        if not self.heads:
            return dataclasses.replace(base, num_attackers=0)
        return dataclasses.replace(base, num_attackers=max(1, num_attackers),
                                   attacker=self.attacker_config(base.attacker))


def _parse_heads(spec: str, name: str) -> tuple[dict[str, str], float | None, str | None]:
    heads = {"pos": "fix", "vol": "fix", "cat": "fix"}   # paper notation (3): unnamed heads are fixed
    vol_fix: float | None = None
    cat_fix: str | None = None
    items = [s.strip() for s in spec.split(",") if s.strip()]
    if not items:
        raise ConfigError(f"variant '{name}': name the learned heads, e.g. saavn:P or saavn:PVC")
    for item in items:
        if "=" not in item:
            letters = item.upper()
            if not letters or any(c not in HEAD_LETTERS for c in letters):
                raise ConfigError(f"variant '{name}': '{item}' is not a set of heads from P, V, C")
            for c in letters:
                heads[HEAD_LETTERS[c]] = "learned"
            continue
        key, value = (s.strip() for s in item.split("=", 1))
        head = HEAD_LETTERS.get(key.upper())
        if head is None:
            raise ConfigError(f"variant '{name}': '{key}' is not one of P, V, C")
        if value.lower() in ("random", "fix", "learned"):
            heads[head] = value.lower()
        elif head == "vol":
            try:
                vol_fix = float(value)
            except ValueError:
                raise ConfigError(f"variant '{name}': V={value} is not a volume in [0, 1] or random/fix") from None
            if not 0.0 <= vol_fix <= 1.0:
                raise ConfigError(f"variant '{name}': V={value} is outside [0, 1]")
            heads["vol"] = "fix"
        elif head == "cat":
            cat_fix = value
            heads["cat"] = "fix"
        else:
            raise ConfigError(f"variant '{name}': P={value} must be random, fix or learned")
    if "learned" not in heads.values():
        raise ConfigError(f"variant '{name}': no attacker head is learned")
    return heads, vol_fix, cat_fix


def parse_variant(name: str) -> Variant:
    """Parse a variant name (see the module docstring); raises ConfigError on a malformed one."""
    raw = name.strip()
    low = raw.lower()
    if low in ("random", "avn", "sa-mdp", "samdp", "sa_mdp"):
        kind = "sa-mdp" if low.startswith("sa") else low
        return Variant(raw, kind)  # type: ignore[arg-type]
    if low == "idl":
        return Variant(raw, "idl", {"pos": "learned", "vol": "learned", "cat": "learned"})
    for prefix in ("saavn", "idl"):
        if low.startswith(prefix + ":"):
            heads, vol_fix, cat_fix = _parse_heads(raw[len(prefix) + 1:], raw)
            return Variant(raw, prefix, heads, vol_fix, cat_fix)  # type: ignore[arg-type]
    raise ConfigError(f"unknown variant '{name}' (known: random, avn, saavn:P|V|C|PVC[,V=0.1,C=name], idl[:X], sa-mdp)")
