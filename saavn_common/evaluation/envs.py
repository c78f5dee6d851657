"""Evaluation environments by name, in the paper's notation (Sec. 4 'Metrics and symbols', Table 2), with
run-independent fixed values (the evaluation protocol, docs/evaluation.md).

``clean``         no attacker
``X_fix``         X ⊆ {P, V, C}: the heads in X play their fixed policy; unnamed heads are fixed too (notation (3))
``X_random``      the heads in X play uniformly at random; unnamed heads are fixed
``X_learned``     the heads in X come from a learned attacker network (a run's own, or ``saavn eval
                  --attacker-from``); unnamed heads are fixed. Needs an attacker that learned every head in X
``learned``       legacy: the run's own attacker in its own training setting (its variant and fixed values)

Fixed policies (:class:`Protocol`, the same for every trained variant): P = a random start node and heading in each
episode, then the constant motion ``pos_fix_action`` (0 = stay); V = the constant volume 0.1; C = the constant
category person6 (the bank's first 'person' voice where it has no person6). A name may end in ``[k=v,...]`` to change
the protocol for that env only: ``V=0.5``, ``C=birds``, ``P=0..3``, ``pool=heard|heard+goal|unheard|all``,
``motion=skipping|sliding``, ``unseen`` (the category head replaced by a random sound unseen in training: the
paper's Tables 13-16) — e.g. ``P_learned[V=0.9]`` (the attack-strength sweep), ``C_random[pool=unheard]`` or
``PVC_learned[unseen]``.
Observation perturbations (:class:`Perturb`) go in the same brackets of any env but ``learned``, ``clean`` included:
``depth_noise=0.05`` (zero-mean Gaussian noise of that std on the normalised depth, clipped to [0, 1]; Table 10) and
``blind`` (depth and RGB zeroed, audio unchanged; Table 11). ``suite:NAME`` expands to a paper table's env list
(:mod:`.eval_suites`).

By (2)–(3) every head is fixed in ``P_fix``, ``V_fix``, ``C_fix`` and ``PVC_fix``, so the four names give the same
environment (the paper does not state other constants for its four fixed columns); ``P_random`` moves at random with
the fixed volume/category, and ``PVC_random`` is the fully random attacker of the paper's (PVC)_random column.
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from typing import Literal

from saavn_common.env.config import HEADS, AttackerConfig, EnvConfig
from saavn_common.errors import ConfigError
from saavn_common.rl.variants import HEAD_LETTERS, Variant

DEFAULT_ENVS = ("clean", "P_fix", "P_random", "V_random", "C_random", "PVC_random", "learned")
"""the evaluator service's default --envs (one run following its own attacker)."""
PROTOCOL_ENVS = ("clean",) + tuple(f"{h}_{m}" for h in ("P", "V", "C", "PVC") for m in ("fix", "random", "learned"))
"""the paper's Table 2 columns plus clean: ``saavn eval``'s default --envs."""
LEARNED = "learned"
_NAME = re.compile(r"(?:(clean)|([PVC]{1,3})_(fix|random|learned))(?:\[([^\]]*)\])?")
"""groups: 1 'clean', 2 the heads, 3 the mode, 4 the [...] settings."""
_MOTIONS = {"stay": 0, "forward": 1, "left": 2, "right": 3}
_HELP = ("known: clean, learned, X_fix, X_random, X_learned with X a subset of P, V, C (e.g. PVC_random), "
         "optionally followed by [V=0.5,C=name,P=0..3,pool=heard|heard+goal|unheard|all,motion=skipping|sliding,"
         "unseen,depth_noise=0.05,blind] (clean: only depth_noise, blind), or suite:NAME")
_ATTACKER_KEYS = ("v", "c", "p", "pool", "motion", "unseen")
_POOLS = ("all", "heard", "unheard", "heard+goal")


@dataclass(frozen=True)
class Protocol:
    """The fixed and random policies of the evaluation attacker: the same for every trained variant."""

    vol_fix: float = 0.1
    """volume alpha of a fixed volume head (the paper's V = 0.1)"""
    cat_fix: str = "person6"
    """sound of a fixed category head (the paper's C = person6); a bank without it: its first 'person' voice"""
    pos_fix_action: int = 0
    """constant motion of a fixed position head after its random start (0 stay, 1 forward, 2 left, 3 right)"""
    vol_motion: Literal["skipping", "sliding"] = "skipping"
    """how a random / learned volume head moves between levels"""
    cat_pool: Literal["all", "heard", "unheard", "heard+goal"] = "heard"
    """categories a random / learned category head may emit: heard = the training pool (the bank without the goal
    sound and the manifest's unheard sounds), so a seen-sound column plays only sounds seen in training; heard+goal
    adds the goal's own sound (the strongest decoy), unheard = the held-out sounds, all = every clip (the protocol
    before the held-out benchmark)"""
    cat_unseen: bool = False
    """the category head, whatever its mode, is replaced by a uniformly random sound of the unheard pool each step:
    "the attacker with the sound of a random category that is unseen in training" (the paper's Tables 13-16)"""

    def describe(self, modes: dict[str, str]) -> str:
        """'P fix (stay after a random start), V=0.1, C learned' for the heads' modes."""
        motion = {v: k for k, v in _MOTIONS.items()}[self.pos_fix_action]
        fixed = {"pos": f"P fix ({motion} after a random start)", "vol": f"V={self.vol_fix:g}",
                 "cat": f"C={self.cat_fix or 'first person voice'}"}
        parts = [fixed[h] if modes[h] == "fix" else f"{'PVC'[i]} {modes[h]}" for i, h in enumerate(HEADS)]
        if self.cat_unseen:
            parts[2] = "C random unseen"
        extra = [f"volume {self.vol_motion}"] if self.vol_motion != "skipping" else []
        extra += [f"category pool {self.cat_pool}"] if self.cat_pool != "heard" and not self.cat_unseen else []
        return ", ".join(parts + extra)


PROTOCOL = Protocol()


@dataclass(frozen=True)
class Perturb:
    """What the agent's visual observations suffer in one evaluation env (sim.py applies it where it renders them:
    ``EnvConfig.depth_noise_std`` / ``blind``); none by default, whatever the trained run's own config says."""

    depth_noise: float = 0.0
    """std of the zero-mean Gaussian noise on the depth image (normalised to [0, 1]; the paper: 0.01, 0.05)"""
    blind: bool = False
    """depth and RGB are zeros (the paper's 'Sound' column: the visual sensor removed)"""

    def apply(self, cfg: EnvConfig) -> EnvConfig:
        return dataclasses.replace(cfg, depth_noise_std=self.depth_noise, blind=self.blind)

    def describe(self) -> str:
        parts = [f"depth noise std {self.depth_noise:g}"] if self.depth_noise > 0 else []
        return ", ".join(parts + (["blind (depth/RGB zeroed)"] if self.blind else []))


@dataclass(frozen=True)
class EvalEnv:
    name: str
    cfg: EnvConfig
    uses_attacker_net: bool = False
    """the learned heads come from the attacker network ('learned' and the X_learned envs)."""
    description: str = ""
    """the attacker in words, e.g. 'P learned, V=0.1, C=person6'."""


def split_env_list(text: str) -> list[str]:
    """'clean,P_fix[V=0.5,C=birds],learned' → items, commas inside [...] kept."""
    items, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth <= 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    return items + [cur]


def _perturb(name: str, item: str, k: str, value: str, obs: dict[str, object]) -> None:
    """One observation setting of a [...] list into ``obs`` (one-line ConfigError for a bad value)."""
    if k == "blind":
        if value.lower() not in ("", "true", "1", "yes", "false", "0", "no"):
            raise ConfigError(f"--envs: {name!r}: '{item}' must be blind, blind=true or blind=false")
        obs["blind"] = value.lower() in ("", "true", "1", "yes")
        return
    try:
        std = float(value)
    except ValueError:
        std = -1.0
    if not 0.0 <= std <= 1.0:
        raise ConfigError(f"--envs: {name!r}: depth_noise={value} is not a std in [0, 1] (the paper: 0.01, 0.05)")
    obs["depth_noise"] = std


def _overrides(name: str, spec: str | None, protocol: Protocol) -> tuple[Protocol, Perturb]:
    if not spec:
        return protocol, Perturb()
    kw: dict[str, object] = {}
    obs: dict[str, object] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = (s.strip() for s in item.partition("="))
        k = key.lower()
        if k in ("blind", "depth_noise") and (sep or k == "blind"):
            _perturb(name, item, k, value, obs)
            continue
        if name.startswith("clean") and k in _ATTACKER_KEYS:
            raise ConfigError(f"--envs: {name!r}: clean has no attacker, '{item}' does not apply (clean takes "
                              "depth_noise=STD, blind)")
        if k == "unseen" and not sep:
            kw["cat_unseen"] = True
            continue
        if not sep or not value:
            raise ConfigError(f"--envs: {name!r}: '{item}' must look like key=value ({_HELP})")
        if k == "v":
            try:
                kw["vol_fix"] = float(value)
            except ValueError:
                raise ConfigError(f"--envs: {name!r}: V={value} is not a volume in [0, 1]") from None
            if not 0.0 <= kw["vol_fix"] <= 1.0:  # type: ignore[operator]
                raise ConfigError(f"--envs: {name!r}: V={value} is outside [0, 1]")
        elif k == "c":
            kw["cat_fix"] = value
        elif k == "p":
            pos = _MOTIONS.get(value.lower(), value)
            if str(pos) not in ("0", "1", "2", "3"):
                raise ConfigError(f"--envs: {name!r}: P={value} is not a motion 0..3 or stay/forward/left/right")
            kw["pos_fix_action"] = int(pos)
        elif k == "pool" and value in _POOLS:
            kw["cat_pool"] = value
        elif k == "motion" and value in ("skipping", "sliding"):
            kw["vol_motion"] = value
        else:
            raise ConfigError(f"--envs: {name!r}: unknown setting '{item}' ({_HELP})")
    return dataclasses.replace(protocol, **kw), Perturb(**obs)  # type: ignore[arg-type]


def _match(name: str):
    m = _NAME.fullmatch(name)
    if m is None or (m.group(2) and len(set(m.group(2))) != len(m.group(2))):
        return None
    return m


def parse_env_names(text: str | list[str] | tuple[str, ...]) -> list[str]:
    """'clean,P_random,suite:blind,learned' → the validated list (suites expanded into
    :class:`~.eval_suites.SuiteEnv` names, order kept, duplicates dropped)."""
    from saavn_common.evaluation import suites as eval_suites

    items = split_env_list(text) if isinstance(text, str) else list(text)
    flat: list[str] = []
    for item in items:
        flat += eval_suites.expand(item) if eval_suites.is_suite(item) else \
            [item if eval_suites.optional(item) else item.strip()]
    names: list[str] = []
    for raw in flat:
        if not raw:
            continue
        if raw != LEARNED:
            m = _match(raw)
            if m is None:
                raise ConfigError(f"--envs: unknown evaluation env {raw!r} ({_HELP})")
            _overrides(raw, m.group(4), PROTOCOL)  # a bad [..] is a one-line error here, not mid-evaluation
        if raw not in names:
            names.append(raw)
        elif not eval_suites.optional(raw):  # named explicitly too: it must apply
            names[names.index(raw)] = raw
    if not names:
        raise ConfigError("--envs: name at least one evaluation env (e.g. clean,PVC_random)")
    return names


def learned_letters(name: str) -> tuple[str, ...]:
    """The heads an ``X_learned`` env takes from the attacker network (() for any other name)."""
    m = _match(name)
    if m is None or m.group(3) != "learned":
        return ()
    return tuple(h for h in HEADS if any(HEAD_LETTERS[c] == h for c in m.group(2)))


def resolve_cat_fix(protocol: Protocol, sounds) -> Protocol:
    """The protocol's fixed category for this sound bank: person6 where the bank has it, else its first 'person'
    voice ('' = the attacker's own rule); an explicit [C=name] that the bank lacks stays (a one-line error later)."""
    if sounds is None or protocol.cat_fix in sounds.names or protocol.cat_fix != PROTOCOL.cat_fix:
        return protocol
    person = [p for p in getattr(sounds, "person", []) if p in sounds.names]
    return dataclasses.replace(protocol, cat_fix=person[0] if person else "")


def _head_shapes(run: AttackerConfig, modes: dict[str, str]) -> dict[str, str]:
    """The learned heads keep the run's action spaces (its attacker network's shape): a volume head trained
    sliding with 3 slide actions slides here too; one with 11 levels is clamped to ±0.1 in a sliding env; the
    category head keeps the run's sounds. Fixed / random heads are the same for every run."""
    out: dict[str, str] = {}
    if modes["vol"] == "learned":
        slides = run.vol_motion == "sliding" and run.slide_head == "step"
        out.update({"vol_motion": "sliding", "slide_head": "step"} if slides else {"slide_head": "level"})
    if modes["cat"] == "learned":
        out["cat_head"] = run.cat_head
    return out


def protocol_env(name: str, base: EnvConfig, num_attackers: int, protocol: Protocol = PROTOCOL, sounds=None
                 ) -> tuple[EnvConfig, str]:
    """(EnvConfig, description) of a protocol env name (clean, X_fix, X_random, X_learned); ``base`` gives only the
    rewards, sensors and episode limits of the run, never its attacker nor its observation noise."""
    m = _match(name)
    if m is None:
        raise ConfigError(f"unknown evaluation env {name!r} ({_HELP})")
    clean, letters, mode, spec = m.groups()
    p, obs = _overrides(name, spec, protocol)
    base = obs.apply(dataclasses.replace(base, episode_order="sequential"))
    extra = "; " + obs.describe() if obs.describe() else ""
    if clean:
        return dataclasses.replace(base, num_attackers=0, attacker=AttackerConfig()), "no attacker" + extra
    p = resolve_cat_fix(p, sounds)
    modes = {h: "fix" for h in HEADS}
    for c in letters:
        modes[HEAD_LETTERS[c]] = mode
    if p.cat_unseen:
        modes["cat"] = "random"
        p = dataclasses.replace(p, cat_pool="unheard")
    kw = dict(vol_motion=p.vol_motion, pos_fix_action=p.pos_fix_action, vol_fix=p.vol_fix,
              # only a fixed category names a sound (a bank without it fails only where it is used)
              cat_fix=p.cat_fix if modes["cat"] == "fix" else "", cat_pool=p.cat_pool)
    kw.update(_head_shapes(base.attacker, modes))
    attacker = AttackerConfig(pos=modes["pos"], vol=modes["vol"], cat=modes["cat"], **kw)  # type: ignore[arg-type]
    return (dataclasses.replace(base, num_attackers=max(1, num_attackers), attacker=attacker),
            p.describe(modes) + extra)


def env_config(name: str, base: EnvConfig, variant: Variant | None, num_attackers: int,
               protocol: Protocol = PROTOCOL, sounds=None) -> EnvConfig | None:
    """The EnvConfig of one named evaluation env, or None when it does not apply to ``variant`` (the variant whose
    attacker network plays the learned heads): 'learned' / 'X_learned' for a variant that did not learn them."""
    if name == LEARNED:
        if variant is None or not variant.learned_heads:
            return None
        return variant.env_config(Perturb().apply(dataclasses.replace(base, episode_order="sequential")),
                                  max(1, num_attackers))
    need = learned_letters(name)
    if need and (variant is None or not set(need) <= set(variant.learned_heads)):
        return None
    return protocol_env(name, base, num_attackers, protocol, sounds)[0]


def describe(name: str, base: EnvConfig, variant: Variant | None, num_attackers: int,
             protocol: Protocol = PROTOCOL, sounds=None) -> str:
    if name == LEARNED:
        return f"the run's own attacker as trained ({variant.name if variant else '?'})"
    return protocol_env(name, base, num_attackers, protocol, sounds)[1]


def resolve(names: list[str], base: EnvConfig, variant: Variant | None, num_attackers: int,
            protocol: Protocol = PROTOCOL, sounds=None) -> list[EvalEnv]:
    """The applicable envs of ``names`` (see :func:`env_config`), in order."""
    out = []
    for name in names:
        cfg = env_config(name, base, variant, num_attackers, protocol, sounds)
        if cfg is not None:
            out.append(EvalEnv(name, cfg, uses_attacker_net=name == LEARNED or bool(learned_letters(name)),
                               description=describe(name, base, variant, num_attackers, protocol, sounds)))
    return out


def env_key(env: EvalEnv) -> str:
    """Identical for two envs that are the same environment (e.g. P_fix and PVC_fix): evaluate once, report both."""
    return json.dumps([dataclasses.asdict(env.cfg), env.uses_attacker_net], sort_keys=True)


def column_label(name: str, variant: Variant | None = None) -> str:
    """Table header: 'learned' shows which heads the attacker learned (the paper's P / V / C / PVC columns)."""
    if name == LEARNED and variant is not None and variant.learned_heads:
        inv = {v: k for k, v in HEAD_LETTERS.items()}
        return "learned " + "".join(inv[h] for h in variant.learned_heads)
    return name

