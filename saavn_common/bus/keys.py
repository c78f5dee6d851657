"""Every Zenoh key expression of a run, in one place. All live under ``saavn/<run_id>/``.

| key expression                              | message          | who puts / declares           | who listens                 |
|---------------------------------------------|------------------|-------------------------------|-----------------------------|
| ``saavn/<run>/chunks/<worker_id>``          | TrajectoryChunk  | each sim_worker (put)         | learner subscribes ``chunks/*`` |
| ``saavn/<run>/weights``                     | Weights          | learner (put, every version)  | workers, evaluator subscribe |
| ``saavn/<run>/weights/latest``              | Weights          | learner queryable             | late joiners ``get`` it on start |
| ``saavn/<run>/config``                      | RunConfig        | learner queryable             | workers / evaluator ``get`` it on start |
| ``saavn/<run>/join``                        | JoinRequest → JoinGrant | learner queryable      | each worker ``get``s a life token |
| ``saavn/<run>/heartbeat/<role>/<id>``       | Heartbeat        | every service (put, ~1 s)     | learner / cluster ``heartbeat/**`` |
| ``saavn/<run>/eval/<env>``                  | EvalResult       | evaluator (put)               | cluster, dashboards ``eval/*`` |
| ``saavn/<run>/control/<target>``            | Control          | operator / ``saavn up``       | each service ``control/*`` (filters by target) |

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


def chunks(run_id: str, worker_id: str) -> str:
    return f"{root(run_id)}/chunks/{check_id(worker_id, 'worker id')}"


def chunks_all(run_id: str) -> str:
    return f"{root(run_id)}/chunks/*"


def weights(run_id: str) -> str:
    return f"{root(run_id)}/weights"


def weights_latest(run_id: str) -> str:
    return f"{root(run_id)}/weights/latest"


def config(run_id: str) -> str:
    return f"{root(run_id)}/config"


def join(run_id: str) -> str:
    return f"{root(run_id)}/join"


def heartbeat(run_id: str, role: str, instance_id: str) -> str:
    return f"{root(run_id)}/heartbeat/{check_id(role, 'role')}/{check_id(instance_id, 'instance id')}"


def heartbeat_all(run_id: str) -> str:
    return f"{root(run_id)}/heartbeat/**"


def alive(run_id: str, role: str, instance_id: str) -> str:
    """A liveliness token: present while the instance's session is (zenoh drops it the moment the session ends)."""
    return f"{root(run_id)}/alive/{check_id(role, 'role')}/{check_id(instance_id, 'instance id')}"


def alive_of(run_id: str, role: str) -> str:
    return f"{root(run_id)}/alive/{check_id(role, 'role')}/*"


def eval_result(run_id: str, env: str) -> str:
    return f"{root(run_id)}/eval/{check_id(env, 'eval env name')}"


def eval_all(run_id: str) -> str:
    return f"{root(run_id)}/eval/*"


def control(run_id: str, target: str = "all") -> str:
    return f"{root(run_id)}/control/{check_id(target, 'control target')}"


def control_all(run_id: str) -> str:
    return f"{root(run_id)}/control/*"


def last_chunk(key: str) -> str:
    """The final chunk of a key expression (the worker id of a chunks key, the env of an eval key)."""
    return str(key).rsplit("/", 1)[-1]
