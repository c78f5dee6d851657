"""The router's access-control list: deny by default, each role allowed exactly the traffic it needs.

Zenoh enforces it in the router, per link, on the peer certificate's common name (``certs.py`` makes one
certificate per role, CN = role). A message is allowed only when an explicit rule matches its kind, direction
and key (the key of a put/query/reply, or of a declared subscription/queryable, must lie *inside* a rule's key
expression: a subscription on ``saavn/**`` is not inside ``saavn/*/weights`` and is refused whole).

Direction is the router's: ``ingress`` = what a role sends in (its puts, declarations, queries, replies),
``egress`` = what the router hands to it (samples of its subscriptions, queries to its queryables, replies).

What the rules say (``saavn/<any run>/`` prefix omitted; ``POLICY`` below, derived from the messages' routes;
docs/security.md has it as a table): the learner puts weights and its heartbeats, receives chunks, heartbeats and Control, and serves
``config`` and ``weights/latest``; a sim worker puts chunks and its heartbeats, receives weights, the learner's
heartbeats and Control, and asks ``config`` / ``weights/latest``; the evaluator the same but puts ``eval/*``
instead of chunks; the operator puts Control, receives heartbeats and eval results, and may ask; the router's own
certificate (and any other common name) may do nothing. Each service declares its liveliness token under
``alive/<its role>/*`` (``token``), and the learner watches the workers' (``watch``: the liveliness subscriber,
its history query, and the tokens and replies handed to it).

A role that puts must also be *told* about the subscriptions its puts are for (``announce``: the router's egress of
``declare_subscriber``): a zenoh client drops a put locally when it believes nobody subscribes, so without it
about half the runs of ``tests/test_security_bus.py`` lost every chunk (observed with zenoh 1.10.2). A worker
that is told ``heartbeat/**`` is subscribed learns only that, never the samples.

What zenoh's ACL (1.x) cannot say, observed in ``tests/test_security_bus.py``: it matches subjects by exact
common name and rules by static key expressions, with no substitution of the peer's identity into a key, so
"a worker puts only under ``chunks/<its own id>``" needs one certificate and one rule per worker id, fixed when the
router starts (workers join with random ids, so the shipped list allows ``chunks/*`` to every worker; the
content checks are the services'). It also cannot look inside a payload: the weights' version or a chunk's
rewards are the services' checks. Which worker *life* a chunk belongs to is bound by the learner instead: a worker
asks ``join`` for a random token that only the learner and that worker see (replies go to the asker, and only the
learner may receive ``chunks/*``); a chunk without a token the learner granted is refused (docs/security.md).
"""

from __future__ import annotations

from typing import Any

from . import wire
from .keys import policy

RUN = "saavn/*"  # any run id: one router may carry several runs of the same CA

# role -> what it may do; keys relative to saavn/<run>/. Derived from the ROUTES each message class declares
# (wire.py) and the liveliness TOKENS (keys.py): a new message's route is its access rule.
POLICY: dict[str, dict[str, tuple[str, ...]]] = policy(wire.ROUTES)

# (policy column, zenoh message, flow at the router)
_GRANTS = (
    ("put", "put", "ingress"),
    ("announce", "declare_subscriber", "egress"),
    ("subscribe", "declare_subscriber", "ingress"),
    ("receive", "put", "egress"),
    ("serve", "declare_queryable", "ingress"),
    ("serve", "query", "egress"),
    ("serve", "reply", "ingress"),
    ("ask", "query", "ingress"),
    ("ask", "reply", "egress"),
    ("token", "liveliness_token", "ingress"),
    ("watch", "declare_liveliness_subscriber", "ingress"),
    ("watch", "liveliness_query", "ingress"),
    ("watch", "liveliness_token", "egress"),
    ("watch", "reply", "egress"),
)


def access_control(policy: dict[str, dict[str, tuple[str, ...]]] | None = None) -> dict[str, Any]:
    """The router's ``access_control`` config section (zenoh 1.x schema) for ``policy`` (default POLICY)."""
    policy = POLICY if policy is None else policy
    rules, subjects, policies = [], [], []
    for role, grants in policy.items():
        subjects.append({"id": role, "cert_common_names": [role]})
        ids = []
        for column, message, flow in _GRANTS:
            if not grants.get(column):
                continue
            rid = f"{role}:{message}:{flow}"
            rules.append({"id": rid, "messages": [message], "flows": [flow], "permission": "allow",
                          "key_exprs": [f"{RUN}/{k}" for k in grants[column]]})
            ids.append(rid)
        if ids:
            policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


if __name__ == "__main__":   # python -m saavn_common.bus.acl: the bus's key table and the router's access list
    import json

    from .keys import key_table
    print(key_table(wire.MESSAGE_TYPES))
    print()
    print(json.dumps(POLICY, indent=1))
