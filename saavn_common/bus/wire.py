"""Every message that crosses the bus, and the only code that turns them into bytes and back.

Encoding: one msgpack map per message, ``{"v": SCHEMA_VERSION, "type": <tag>, <fields>...}``; numpy arrays as
typed buffers (``codec.py``). No pickle anywhere: a peer can at worst send bytes that fail validation, which raises
:class:`WireError` with a ``reason`` from the closed set :data:`REASONS` (the learner's "chunks rejected by reason"
metric label). Every field a consumer acts on is a typed field of its message class, checked on decode; the only
free-form maps are display/diagnostic ones (``Heartbeat.counters``, ``EvalResult.metrics``, episode dicts).

A trajectory chunk holds exactly the arrays of the learner's ``rl.trajectory.Batch`` (same names, same time-major
layout), checked against the run's :class:`ChunkSpec` (observation spec, action heads, rollout length T, recurrent
state size, reward bound), so a worker from another run or with another config cannot feed wrongly shaped or
out-of-range data into the PPO update.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, TypeVar

import msgpack
import numpy as np

from .codec import (DTYPES, NARROWS, REASONS, WireError, arrays_map, check_float, check_id, check_int,  # noqa: F401
                    check_scalars, check_str, check_template, decode_array, encode_array, finite, get_arrays,
                    one_of, plain_map, same_keys)
from .codec import AGENT_ARRAYS, ATTACKER_ARRAYS, CHUNK_ARRAYS, ChunkSpec  # noqa: F401
from .chunkcheck import validate_chunk
from .keys import Route
from .zerocopy import as_bytes, packb, unpack_views

SCHEMA_VERSION = 4  # 3: chunks in the Batch layout, typed heartbeat/control/weights fields; 4: worker lives (join)
#                                                                                  and on-demand request ids

# --------------------------------------------------------------------------------------------- messages

class Message(abc.ABC):
    """Base of every wire message: ``TYPE`` names it on the wire, ``to_wire`` gives its plain msgpack map,
    ``from_wire(obj, ctx)`` checks every field (``ctx`` carries what the receiver validates against)."""

    TYPE: ClassVar[str]
    LIMIT: ClassVar[int]
    """the largest encoding accepted, in bytes (a chunk's own bound is tightened by its ChunkSpec)."""
    ROUTES: ClassVar[tuple[Route, ...]] = ()
    """where it travels and who may send / receive it (keys.py); a reply-only message has none."""

    @abc.abstractmethod
    def to_wire(self) -> dict[str, Any]:
        ...

    @classmethod
    @abc.abstractmethod
    def from_wire(cls, obj: dict, ctx: "Expect") -> "Message":
        ...

    def encode(self) -> bytes:
        return encode(self)


M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class Expect:
    """What a receiver validates a message against: the run's ChunkSpec (chunks), the networks' (shape, dtype)
    template (weights)."""

    spec: ChunkSpec | None = None
    template: Mapping[str, Mapping[str, tuple[tuple[int, ...], Any]]] | None = None


@dataclass(eq=False)
class TrajectoryChunk(Message):
    """T steps of B environments from one worker, sampled with policy ``policy_version`` (see ChunkSpec)."""

    TYPE: ClassVar[str] = "chunk"
    LIMIT: ClassVar[int] = 512 << 20
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("chunks/{worker_id}", "bulk", send=("sim_worker",), hear=("learner",)),)
    run_id: str
    worker_id: str
    seq: int
    policy_version: int
    obs: dict[str, np.ndarray]
    """(T+1, B, ...) per observation: the T observations acted on, then the bootstrap one."""
    arrays: dict[str, np.ndarray]
    """the AGENT_ARRAYS (and ATTACKER_ARRAYS) by name."""
    policy_epoch: int = 0
    """epoch of the learner whose weights sampled it (Weights.epoch): a chunk of another epoch is never used."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    created: float = field(default_factory=time.time)
    token: str = ""
    """the learner's grant for this worker life (JoinGrant.token): only the worker and the learner know it, so a
    chunk with another life's token, or none, is refused and cannot touch that life's sequence numbers."""

    @property
    def T(self) -> int:
        return int(self.arrays["rewards"].shape[0])

    @property
    def B(self) -> int:
        return int(self.arrays["rewards"].shape[1])

    @property
    def steps(self) -> int:
        return self.T * self.B

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "worker_id": self.worker_id, "seq": int(self.seq),
                "policy_version": int(self.policy_version), "policy_epoch": int(self.policy_epoch),
                "obs": arrays_map(self.obs, "obs"), "arrays": arrays_map(self.arrays, "arrays"),
                "episodes": [plain_map(e) for e in self.episodes], "created": float(self.created),
                "token": self.token}

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "TrajectoryChunk":
        spec = ctx.spec
        max_episodes = spec.max_episodes if spec else 1 << 16
        episodes = obj["episodes"]
        if not isinstance(episodes, list) or len(episodes) > max_episodes:
            raise WireError("bad_field", f"episodes: expected a list of at most {max_episodes} maps")
        chunk = cls(
            run_id=check_id(obj["run_id"], "run_id"), worker_id=check_id(obj["worker_id"], "worker_id"),
            seq=check_int(obj["seq"], "seq"), policy_version=check_int(obj["policy_version"], "policy_version"),
            policy_epoch=check_int(obj["policy_epoch"], "policy_epoch"),
            obs=get_arrays(obj, "obs"), arrays=get_arrays(obj, "arrays"),
            episodes=[check_scalars(e, f"episodes[{i}]") for i, e in enumerate(episodes)],
            created=check_float(obj["created"], "created"), token=check_str(obj["token"], "token", 64))
        validate_chunk(chunk, spec)
        return chunk


@dataclass(eq=False)
class Weights(Message):
    """Versioned parameters: network name ("agent", "attacker") -> state dict as named numpy arrays.

    ``epoch`` counts the learner's starts (persisted in its checkpoint): a learner resumed from an older checkpoint
    publishes lower versions of a newer epoch, and receivers order weights by (epoch, version), see :meth:`newer`.

    Decoded arrays are read-only views into the received payload (``zerocopy.unpack_views``): ``load_arrays``
    copies them into the parameters, the one copy between the payload and the model. A learner may narrow float32
    entries to float16 on the wire (``dist.weights_dtype``); a template that wants float32 accepts them."""

    TYPE: ClassVar[str] = "weights"
    LIMIT: ClassVar[int] = 1 << 30
    ROUTES: ClassVar[tuple[Route, ...]] = (
        Route("weights", "bulk_high", send=("learner",), hear=("sim_worker", "evaluator")),
        Route("weights/latest", "query", send=("learner",), hear=("sim_worker", "evaluator", "operator")),
    )
    run_id: str
    version: int
    tensors: dict[str, dict[str, np.ndarray]]
    steps: int = 0
    """environment steps trained into these weights."""
    update: int = 0
    """PPO updates behind these weights."""
    created: float = field(default_factory=time.time)
    epoch: int = 0

    def newer(self, epoch: int, version: int) -> bool:
        """These weights replace a receiver's (epoch, version): a newer epoch always, the same one by version."""
        return self.epoch > epoch or (self.epoch == epoch and self.version > version)

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "version": int(self.version), "epoch": int(self.epoch),
                "tensors": {net: arrays_map(sd, f"tensors[{net}]") for net, sd in self.tensors.items()},
                "steps": int(self.steps), "update": int(self.update), "created": float(self.created)}

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "Weights":
        tensors = obj["tensors"]
        if not isinstance(tensors, dict) or len(tensors) > 16:
            raise WireError("bad_field", "tensors: expected a map of at most 16 networks")
        out: dict[str, dict[str, np.ndarray]] = {}
        for net in tensors:
            check_str(net, "tensors key", 64)
            out[net] = get_arrays(tensors, net, cap=100_000)
            for name, arr in out[net].items():
                finite(arr, f"tensors[{net}][{name}]")
        w = cls(run_id=check_id(obj["run_id"], "run_id"), version=check_int(obj["version"], "version"),
                epoch=check_int(obj["epoch"], "epoch"), tensors=out, steps=check_int(obj["steps"], "steps"),
                update=check_int(obj["update"], "update"), created=check_float(obj["created"], "created"))
        if ctx.template is not None:
            check_template(w.tensors, ctx.template)
        return w

    def nbytes(self) -> int:
        return sum(a.nbytes for sd in self.tensors.values() for a in sd.values())


ROLES = ("sim_worker", "learner", "evaluator", "router", "cluster")
STATUSES = ("starting", "waiting_weights", "running", "evaluating", "stopping")


@dataclass(eq=False)
class Heartbeat(Message):
    """Periodic liveness + status of one service instance. ``counters`` is for display and metrics only: what a
    peer acts on is a typed field."""

    TYPE: ClassVar[str] = "heartbeat"
    LIMIT: ClassVar[int] = 64 << 10
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("heartbeat/{role}/{id}", "lossy", send=("learner", "sim_worker", "evaluator"),
                  hear=("learner", "sim_worker", "evaluator", "operator"), sub="heartbeat/**",
                  narrow={"sim_worker": "heartbeat/learner/*", "evaluator": "heartbeat/learner/*"}),)
    run_id: str
    role: str
    id: str
    seq: int
    status: str = "running"
    policy_version: int = -1
    epoch: int = 0
    """the learner epoch of the weights this instance holds (the learner: its own)."""
    steps: int = 0
    """environment steps: sampled (worker), trained (learner), evaluated (evaluator)."""
    steps_target: int = 0
    """learner: the run's --steps."""
    done: bool = False
    """learner: steps >= steps_target (workers and evaluators with --exit-when-done stop)."""
    lag: float = 0.0
    """learner: mean policy lag of the last update's chunks."""
    pid: int = 0
    host: str = ""
    metrics_port: int = 0
    counters: dict[str, Any] = field(default_factory=dict)
    time: float = field(default_factory=time.time)
    served: str = ""
    """evaluator: the request id (Control.request) of the last on-demand evaluation it finished."""

    def to_wire(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["counters"] = plain_map(self.counters)
        d.update(done=bool(self.done), lag=float(self.lag), steps=int(self.steps))
        return d

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "Heartbeat":
        if type(obj["done"]) is not bool:
            raise WireError("bad_field", "done: expected a boolean")
        return cls(run_id=check_id(obj["run_id"], "run_id"), role=one_of(obj["role"], "role", ROLES),
                   id=check_id(obj["id"], "id"), seq=check_int(obj["seq"], "seq"),
                   status=one_of(obj["status"], "status", STATUSES),
                   policy_version=check_int(obj["policy_version"], "policy_version", lo=-1),
                   epoch=check_int(obj["epoch"], "epoch"), steps=check_int(obj["steps"], "steps"),
                   steps_target=check_int(obj["steps_target"], "steps_target"), done=obj["done"],
                   lag=check_float(obj["lag"], "lag"), pid=check_int(obj["pid"], "pid"),
                   host=check_str(obj["host"], "host", 255), metrics_port=check_int(obj["metrics_port"], "metrics_port"),
                   counters=check_scalars(obj["counters"], "counters"), time=check_float(obj["time"], "time"),
                   served=check_str(obj["served"], "served", 64))


@dataclass(eq=False)
class EvalResult(Message):
    """Scores of one policy version in one environment (clean or an attacker setting) on one split."""

    TYPE: ClassVar[str] = "eval"
    LIMIT: ClassVar[int] = 1 << 20
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("eval/{env}", "interactive_low", send=("evaluator",), hear=("operator",)),)
    run_id: str
    policy_version: int
    split: str
    env: str
    episodes: int
    metrics: dict[str, Any]
    """spl, sspl, success, r_mean, dtg, ndtg, ... (means over episodes; see env/metrics.py)."""
    variant: str = ""
    evaluator_id: str = ""
    time: float = field(default_factory=time.time)
    request: str = ""
    """the on-demand request (Control.request) this result answers; empty for a scheduled evaluation."""

    def to_wire(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["metrics"] = plain_map(self.metrics)
        return d

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "EvalResult":
        return cls(run_id=check_id(obj["run_id"], "run_id"),
                   policy_version=check_int(obj["policy_version"], "policy_version", lo=-1),
                   split=check_str(obj["split"], "split", 128), env=check_str(obj["env"], "env", 128),
                   episodes=check_int(obj["episodes"], "episodes"),
                   metrics=check_scalars(obj["metrics"], "metrics"), variant=check_str(obj["variant"], "variant", 128),
                   evaluator_id=check_str(obj["evaluator_id"], "evaluator_id", 64), time=check_float(obj["time"], "time"),
                   request=check_str(obj["request"], "request", 64))


COMMANDS = ("stop", "eval", "checkpoint", "pause", "resume")


@dataclass(eq=False)
class Control(Message):
    """An operator/cluster command to one target ("all", a role, or an instance id). ``eval`` takes ``split``,
    ``envs`` (comma list) and ``episodes`` (empty / 0: the evaluator's own)."""

    TYPE: ClassVar[str] = "control"
    LIMIT: ClassVar[int] = 64 << 10
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("control/{target}", "interactive_high", send=("operator",),
                  hear=("learner", "sim_worker", "evaluator")),)
    run_id: str
    command: str
    target: str = "all"
    split: str = ""
    envs: str = ""
    episodes: int = 0
    seq: int = 0
    issued_at: float = field(default_factory=time.time)
    request: str = ""
    """eval: the request's id, echoed by its results and the evaluator's heartbeat (``served``) once done, so the
    asker tracks *its* evaluation across evaluator restarts (a re-sent request with the same id is one request)."""

    def to_wire(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "Control":
        return cls(run_id=check_id(obj["run_id"], "run_id"), command=one_of(obj["command"], "command", COMMANDS),
                   target=check_id(obj["target"], "target"), split=check_str(obj["split"], "split", 128),
                   envs=check_str(obj["envs"], "envs", 512), episodes=check_int(obj["episodes"], "episodes"),
                   seq=check_int(obj["seq"], "seq"), issued_at=check_float(obj["issued_at"], "issued_at"),
                   request=check_str(obj["request"], "request", 64))

    def addressed_to(self, role: str, instance: str) -> bool:
        return self.target in ("all", role, instance)


MAX_CONFIG = 256 << 10  # characters of a run's JSON configuration


@dataclass(eq=False)
class RunConfig(Message):
    """The run's resolved configuration as JSON text (``to_dict`` of the learner's config dataclass): everything a
    stateless worker or evaluator needs to build the same environments and networks. Served by the learner on the
    ``config`` queryable; the receiver validates the content with its own dataclass (``config.from_dict``)."""

    TYPE: ClassVar[str] = "run_config"
    LIMIT: ClassVar[int] = 512 << 10
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("config", "query", send=("learner",), hear=("sim_worker", "evaluator", "operator")),)
    run_id: str
    config: str
    created: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "config": self.config, "created": float(self.created)}

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "RunConfig":
        text = check_str(obj["config"], "config", MAX_CONFIG)
        try:
            parsed = json.loads(text)
        except ValueError:
            raise WireError("bad_field", "config: not JSON text") from None
        if not isinstance(parsed, dict):
            raise WireError("bad_field", "config: JSON text must hold an object")
        return cls(run_id=check_id(obj["run_id"], "run_id"), config=text,
                   created=check_float(obj["created"], "created"))

    def data(self) -> dict[str, Any]:
        return json.loads(self.config)


@dataclass(eq=False)
class JoinRequest(Message):
    """A sim worker asking the learner for a new life (the ``join`` queryable): at start and whenever it follows a
    new learner epoch. ``worker_id`` is the worker's label (its chunks' key and display name)."""

    TYPE: ClassVar[str] = "join"
    LIMIT: ClassVar[int] = 4 << 10
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("join", "query", send=("learner",), hear=("sim_worker",)),)  # -> JoinGrant
    run_id: str
    worker_id: str
    created: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "JoinRequest":
        return cls(run_id=check_id(obj["run_id"], "run_id"), worker_id=check_id(obj["worker_id"], "worker_id"),
                   created=check_float(obj["created"], "created"))


@dataclass(eq=False)
class JoinGrant(Message):
    """The learner's answer to a JoinRequest: a fresh random ``token`` naming this worker life. Replies go only to
    the asker and only the learner receives chunks, so no other peer learns it (docs/security.md)."""

    TYPE: ClassVar[str] = "join_grant"
    LIMIT: ClassVar[int] = 4 << 10
    run_id: str
    worker_id: str
    token: str
    epoch: int
    """the learner epoch that granted it (a new learner life knows none of the old tokens)."""
    created: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "JoinGrant":
        return cls(run_id=check_id(obj["run_id"], "run_id"), worker_id=check_id(obj["worker_id"], "worker_id"),
                   token=check_str(obj["token"], "token", 64), epoch=check_int(obj["epoch"], "epoch"),
                   created=check_float(obj["created"], "created"))


@dataclass(eq=False)
class CheckpointNote(Message):
    """The learner wrote its checkpoint: a run's recovery point, seen by operators (``saavn tail``) off its disk."""

    TYPE: ClassVar[str] = "checkpoint"
    LIMIT: ClassVar[int] = 4 << 10
    ROUTES: ClassVar[tuple[Route, ...]] = (Route("checkpoint", "interactive_low", send=("learner",),
                                                 hear=("operator",)),)
    run_id: str
    version: int
    step: int
    size: int
    """bytes of checkpoint.pt."""
    seconds: float
    """how long the write took."""
    created: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "version": int(self.version), "step": int(self.step), "size": int(self.size),
                "seconds": float(self.seconds), "created": float(self.created)}

    @classmethod
    def from_wire(cls, obj: dict, ctx: Expect) -> "CheckpointNote":
        return cls(run_id=check_id(obj["run_id"], "run_id"), **{k: check_int(obj[k], k) for k in ("version", "step",
                   "size")}, seconds=check_float(obj["seconds"], "seconds"), created=check_float(obj["created"],
                   "created"))


# The decode dispatch table: wire tag -> message class (its fields are what the map must hold, exactly).
MESSAGE_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (TrajectoryChunk, Weights, Heartbeat, EvalResult, Control,
                                                                RunConfig, JoinRequest, JoinGrant, CheckpointNote)}
MAX_LIMIT = max(c.LIMIT for c in MESSAGE_TYPES.values())
ROUTES: list[Route] = [r for c in MESSAGE_TYPES.values() for r in c.ROUTES]   # every key of the bus
_FIELDS = {tag: {f.name for f in dataclasses.fields(cls)} for tag, cls in MESSAGE_TYPES.items()}  # type: ignore


# --------------------------------------------------------------------------------------------- codec

def encode(msg: Message) -> bytes:
    body = msg.to_wire()
    body["v"] = SCHEMA_VERSION
    body["type"] = msg.TYPE
    data = packb(body)  # msgpack.packb's bytes, each array copied once (zerocopy.py)
    if len(data) > msg.LIMIT:
        raise WireError("too_large", f"{msg.TYPE} of {len(data)} bytes > limit {msg.LIMIT}")
    return data


def decode(data: Any, expect: type[M] | None = None, *, spec: ChunkSpec | None = None, run_id: str | None = None,
           template: Mapping[str, Mapping[str, tuple[tuple[int, ...], Any]]] | None = None) -> M:
    """Bytes -> message. ``expect`` pins the type; ``spec`` validates chunks, ``template`` weights; ``run_id``
    rejects messages of other runs. Raises WireError (never anything else) on bad input. With ``expect=Weights``
    the arrays are read-only views into ``data`` (no copy of the ~32 MB; they keep ``data`` alive)."""
    views = expect is Weights
    data = as_bytes(data, copy=not views)
    limit = spec.max_bytes() if (spec is not None and expect in (None, TrajectoryChunk)) else (
        expect.LIMIT if expect is not None else MAX_LIMIT)
    if len(data) > limit:
        raise WireError("too_large", f"{len(data)} bytes > limit {limit}")
    try:
        obj = unpack_views(data) if views else msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except WireError:
        raise
    except Exception as exc:  # msgpack raises several types (ValueError, FormatError, StackError, ...)
        raise WireError("malformed", f"not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise WireError("malformed", f"top level is {type(obj).__name__}, not a map")
    v = obj.pop("v", None)
    if v != SCHEMA_VERSION:
        raise WireError("schema_version", f"schema version {str(v)[:16]!r}, this build speaks {SCHEMA_VERSION}")
    tag = obj.pop("type", None)
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise WireError("wrong_type", f"unknown message type {str(tag)[:32]!r}")
    if expect is not None and cls is not expect:
        raise WireError("wrong_type", f"got a {tag} message, expected {expect.TYPE}")
    if cls.TYPE != "chunk" and len(data) > cls.LIMIT:
        raise WireError("too_large", f"{tag} of {len(data)} bytes > limit {cls.LIMIT}")
    same_keys(obj, _FIELDS[tag], tag)
    try:
        msg = cls.from_wire(obj, Expect(spec, template))
    except WireError:
        raise
    except Exception as exc:  # defensive: any slip in validation must still be a counted rejection
        raise WireError("bad_field", f"{tag}: {type(exc).__name__}: {str(exc)[:200]}") from None
    if run_id is not None and msg.run_id != run_id:  # type: ignore[attr-defined]
        raise WireError("run_id", f"message of run {msg.run_id!r}, this is run {run_id!r}")  # type: ignore[attr-defined]
    return msg  # type: ignore[return-value]
