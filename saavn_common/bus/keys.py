"""The key space of a run: everything lives under ``saavn/<run_id>/``. Which key each message takes, who puts and
who listens is declared on the message class (``wire.py`` ``ROUTES``); ``python -m saavn_common.bus.acl`` prints
the table (docs/architecture.md has it).

``<target>`` is ``all``, a role (``sim_worker``, ``learner``, ``evaluator``) or one instance id.
``weights`` and ``weights/latest`` are distinct keys on purpose: a subscriber on ``weights`` never sees query
traffic, and the queryable only answers ``get`` on ``weights/latest``.
Ids (run, worker, role, env, target) are single key chunks: ``[A-Za-z0-9][A-Za-z0-9_.-]{0,63}`` -- no ``/``,
wildcards (``*``, ``$*``) or selector characters, so a peer cannot widen a subscription through an id.

Routes. Where a wire message travels: one :class:`Route` per key, declared on the message class (``wire.py``,
``ROUTES``), beside its size limit (``LIMIT``).

A route says the key under ``saavn/<run>/`` (placeholders name the message's own id fields), how it travels
(``qos``: a pub/sub class, or ``query`` for a queryable answered by ``send`` and asked by ``hear``) and which roles
send and receive it. Everything else is derived from these declarations, so adding a message is its class in
``wire.py`` plus the code that sends and reads it:

* the router's deny-by-default access list (:func:`policy`, used by ``acl.py``),
* every key and subscription pattern (:meth:`Route.key_for`, :attr:`Route.sub`),
* the zenoh priority and congestion control of each put (``channels.py`` maps the ``qos`` names).

Liveliness tokens are not messages; :data:`TOKENS` is their one route.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from ..errors import ConfigError

PREFIX = "saavn"
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


def is_valid_id(value: str) -> bool:
    return isinstance(value, str) and _ID.fullmatch(value) is not None


def check_id(value: str, what: str = "id") -> str:
    """Raise ConfigError (one line) for an id that cannot be a single key chunk."""
    if not is_valid_id(value):
        raise ConfigError(f"{what} {value!r} must match [A-Za-z0-9][A-Za-z0-9_.-]* (at most 64 characters)")
    return value


def root(run_id: str) -> str:
    return f"{PREFIX}/{check_id(run_id, 'run id')}"


def last_chunk(key: str) -> str:
    """The final chunk of a key expression (the worker id of a chunks key, the env of an eval key)."""
    return str(key).rsplit("/", 1)[-1]


# --------------------------------------------------------------------------------------------- routes

ROLES = ("learner", "sim_worker", "evaluator", "operator")   # the certificate roles the access list speaks of
QOS = ("bulk", "bulk_high", "lossy", "interactive_low", "interactive_high", "query")
_FIELD = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class Route:
    """One key of the bus and who may use it."""

    key: str
    """relative to ``saavn/<run>/``; ``{field}`` is a single key chunk filled from the message's field."""
    qos: str
    """one of :data:`QOS`: ``bulk`` (reliable, blocks; chunks), ``bulk_high`` (weights), ``lossy`` (dropped under
    congestion; heartbeats), ``interactive_low`` / ``interactive_high`` (small, overtake bulk; eval, control),
    ``query`` (a queryable: ``send`` serves, ``hear`` asks)."""
    send: tuple[str, ...]
    """roles that put it (pub/sub) or answer it (query)."""
    hear: tuple[str, ...]
    """roles that subscribe (pub/sub) or ask (query)."""
    sub: str = ""
    """the subscription pattern (default: the key with every placeholder a ``*``)."""
    narrow: dict[str, str] = field(default_factory=dict)
    """role -> the only part of ``sub`` the router hands to it (e.g. workers hear only the learner's heartbeats)."""

    def __post_init__(self) -> None:
        if self.qos not in QOS:
            raise ValueError(f"route {self.key}: qos {self.qos!r} is not one of {QOS}")
        unknown = set(self.send + self.hear + tuple(self.narrow)) - set(ROLES)
        if unknown:
            raise ValueError(f"route {self.key}: unknown roles {sorted(unknown)}")
        if not self.sub:
            object.__setattr__(self, "sub", _FIELD.sub("*", self.key))

    @property
    def fields(self) -> list[str]:
        return _FIELD.findall(self.key)

    def key_for(self, run_id: str, msg: Any = None, **ids: str) -> str:
        """The full key of one message (its id fields, or ``ids``), every id checked to be one key chunk."""
        values = {f: check_id(str(ids[f] if f in ids else getattr(msg, f)), f) for f in self.fields}
        return f"{root(run_id)}/{self.key.format(**values)}"

    def pattern(self, run_id: str, **ids: str) -> str:
        """The full subscription key expression; ``ids`` narrow it (the other fields stay ``*``)."""
        if not ids:
            return f"{root(run_id)}/{self.sub}"
        return f"{root(run_id)}/" + _FIELD.sub(lambda m: check_id(ids[m[1]], m[1]) if m[1] in ids else "*", self.key)

    def sent_as(self, role: str) -> str:
        """What ``role`` may put: the key with its own role filled in (heartbeats, tokens), other ids ``*``."""
        return _FIELD.sub(lambda m: role if m[1] == "role" else "*", self.key)


TOKENS = Route("alive/{role}/{id}", "lossy", send=("learner", "sim_worker", "evaluator"), hear=("learner",),
               narrow={"learner": "alive/sim_worker/*"})


def policy(routes: list[Route], tokens: Route = TOKENS) -> dict[str, dict[str, tuple[str, ...]]]:
    """role -> access-list column -> keys (the columns of ``acl.py``), derived from the routes."""
    out: dict[str, dict[str, list[str]]] = {r: {c: [] for c in ("put", "announce", "subscribe", "receive", "serve",
                                                                "ask")} for r in ROLES}

    def add(role: str, column: str, key: str) -> None:
        if key not in out[role][column]:
            out[role][column].append(key)
    for r in routes:
        for role in r.send:
            if r.qos == "query":
                add(role, "serve", r.key)
            else:
                add(role, "put", r.sent_as(role))
                add(role, "announce", r.sub)   # a client drops puts nobody it knows of subscribes to
        for role in r.hear:
            if r.qos == "query":
                add(role, "ask", r.key)
            else:
                add(role, "subscribe", r.sub)
                add(role, "receive", r.narrow.get(role, r.sub))
    for role in tokens.send:
        out[role]["token"] = [tokens.sent_as(role)]
    for role in tokens.hear:
        out[role]["watch"] = [tokens.narrow.get(role, tokens.sub)]
    return {role: {c: tuple(v) for c, v in cols.items()} for role, cols in out.items()}


def key_table(messages: dict[str, Any]) -> str:
    """The key table of the bus as Markdown: every route of ``messages`` (wire.MESSAGE_TYPES) and the tokens."""
    rows = ["| key under `saavn/<run>/` | message | qos | sent / answered by | heard / asked by |",
            "|---|---|---|---|---|"]
    for cls in messages.values():
        for r in cls.ROUTES:
            rows.append(f"| `{r.key}` | {cls.__name__} | {r.qos} | {', '.join(r.send)} | "
                        + ", ".join(f"{h} (`{r.narrow[h]}`)" if h in r.narrow else h for h in r.hear) + " |")
    rows.append(f"| `{TOKENS.key}` | (liveliness token) | - | {', '.join(TOKENS.send)} | "
                + ", ".join(f"{h} (`{TOKENS.narrow.get(h, TOKENS.sub)}`)" for h in TOKENS.hear) + " |")
    return "\n".join(rows)
