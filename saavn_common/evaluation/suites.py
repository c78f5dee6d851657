"""Named evaluation suites: one word (``--envs suite:blind``) for the env list behind a table of the paper, so a
researcher does not retype nine bracketed names (docs/evaluation.md, "Robustness suites").

A suite's members are :class:`SuiteEnv` strings: ordinary env names that remember their suite, so that ``saavn eval``
skips (and lists) a member it cannot play — a ``*_learned`` env without a learned attacker — instead of failing, as
it does for its default list. An env named explicitly still has to apply.
"""

from __future__ import annotations

from saavn_common.errors import ConfigError

STRENGTHS = (0.1, 0.3, 0.5, 0.7, 0.9)
"""the fixed volumes of Fig. 5 (the paper's five sound attackers)."""
DEPTH_NOISE = (0.01, 0.05)
"""the std levels of Table 10 (zero-mean Gaussian noise on the normalised depth image)."""


class SuiteEnv(str):
    """An env name that came from a suite (``.suite``): skippable where its attacker is missing."""

    suite: str = ""

    def __new__(cls, name: str, suite: str) -> "SuiteEnv":
        obj = super().__new__(cls, name)
        obj.suite = suite
        return obj


def _levels(envs: tuple[str, ...], key: str, values) -> tuple[str, ...]:
    """Each env unperturbed, then at each value: ('clean', 'clean[k=v1]', ...)."""
    return tuple(n for env in envs for n in (env, *(f"{env}[{key}={v:g}]" for v in values)))


_PAPER = ("clean",) + tuple(f"{h}_{m}" for h in ("P", "V", "C", "PVC") for m in ("fix", "random", "learned"))
_ATTACKED = ("clean", "PVC_random", "PVC_learned")
SUITES: dict[str, tuple[tuple[str, ...], str]] = {
    "paper": (_PAPER, "Table 2 (and Table 9): clean and the twelve P/V/C/PVC fix/random/learned columns"),
    "unseen": (tuple(n for h in ("P", "V", "C", "PVC") for n in (f"{h}_learned", f"{h}_learned[unseen]")),
               "Tables 13-16: each learned attacker as trained ('seen') and with its category replaced by a random "
               "sound unseen in training ('Unseen'; the bank's unheard pool)"),
    "depth_noise": (_levels(_ATTACKED, "depth_noise", DEPTH_NOISE),
                    "Table 10: Gaussian depth noise, std 0 / 0.01 / 0.05 (the paper: under the PVC attacker)"),
    "blind": (tuple(n for e in _ATTACKED for n in (e, f"{e}[blind]")),
              "Table 11: 'Visual + Sound' vs 'Sound' (visual input zeroed), the paper: under the PVC attacker"),
    "volume_motion": (tuple(n for e in ("V_random", "PVC_random", "PVC_learned") for n in (e, f"{e}[motion=sliding]")),
                      "Table 12: the attacker's volume by skipping vs sliding"),
    "strength": (tuple(f"P_learned[V={v:g}]" for v in STRENGTHS) + tuple(f"P_random[V={v:g}]" for v in STRENGTHS),
                 "Fig. 5: P learned, C=person6, V fixed at 0.1 ... 0.9 (P_random: the same sweep without a network)"),
    "strength_fix": (tuple(f"PVC_fix[V={v:g}]" for v in STRENGTHS),
                     "Fig. 5 without a learned attacker: every head fixed, V = 0.1 ... 0.9"),
}
SUITES["appendix"] = (tuple(dict.fromkeys(n for s in ("depth_noise", "blind", "volume_motion", "strength")
                                          for n in SUITES[s][0])),
                      "Tables 10-12 and Fig. 5 together")


def expand(token: str) -> list[SuiteEnv]:
    """'suite:blind' → its env names; an unknown suite is one ConfigError line naming the known ones."""
    name = token.strip()[len("suite:"):].strip().lower()
    if name not in SUITES:
        raise ConfigError(f"--envs: unknown suite {token.strip()!r} (known: "
                          f"{', '.join('suite:' + s for s in SUITES)})")
    return [SuiteEnv(n, name) for n in SUITES[name][0]]


def is_suite(token: str) -> bool:
    return token.strip().lower().startswith("suite:")


def optional(name: str) -> bool:
    """True for a suite member: skipped, not an error, where it cannot be played."""
    return isinstance(name, SuiteEnv)
