"""The key space of a run: everything lives under ``saavn/<run_id>/``. Which key each message takes, who puts and
who listens is declared on the message class (``wire.py`` ``ROUTES``); ``python -m saavn_common.bus.acl`` prints
the table (docs/architecture.md has it).

``<target>`` is ``all``, a role (``sim_worker``, ``learner``, ``evaluator``) or one instance id.
``weights`` and ``weights/latest`` are distinct keys on purpose: a subscriber on ``weights`` never sees query
traffic, and the queryable only answers ``get`` on ``weights/latest``.
Ids (run, worker, role, env, target) are single key chunks: ``[A-Za-z0-9][A-Za-z0-9_.-]{0,63}`` -- no ``/``,
wildcards (``*``, ``$*``) or selector characters, so a peer cannot widen a subscription through an id.
"""

from __future__ import annotations

import re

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
