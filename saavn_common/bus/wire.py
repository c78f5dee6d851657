"""Every message that crosses the bus, and the only code that turns them into bytes and back.

Encoding: one msgpack map per message, ``{"v": SCHEMA_VERSION, "type": <tag>, <fields>...}``.  Numpy arrays travel
as ``{"dtype": <name>, "shape": [..], "data": <bin>}`` with little-endian data and a dtype whitelist; decoding
wraps the received bytes with ``np.frombuffer`` (no copy beyond msgpack's own, and the arrays are read-only).
No pickle anywhere: a peer can at worst send bytes that fail validation, which raises :class:`WireError` with a
``reason`` from the closed set :data:`REASONS` (the learner's "chunks rejected by reason" metric label).

Trajectory chunks are checked against a :class:`ChunkSpec` built from the run's spaces (observation spec, action
heads, rollout length T, recurrent state sizes), so a worker from another run or with another config cannot feed
wrongly shaped data into the PPO update.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, TypeVar

import msgpack
import numpy as np

from . import keys

SCHEMA_VERSION = 2  # 2: learner epochs (Weights.epoch, TrajectoryChunk.policy_epoch)

# Closed set of rejection reasons: bounded label cardinality for metrics, stable strings for logs/tests.
REASONS: tuple[str, ...] = (
    "too_large",       # message bigger than the limit for its type
    "malformed",       # not msgpack, not a map, truncated, trailing bytes
    "schema_version",  # "v" missing or not SCHEMA_VERSION
    "wrong_type",      # unknown "type" tag or not the expected message type
    "missing_field",   # a required field / observation / head is absent
    "bad_field",       # a field of the wrong kind, an unknown field, a bad id
    "dtype",           # array dtype not whitelisted or not the one the spec wants
    "shape",           # array shape inconsistent with the spec or with the other arrays
    "size_mismatch",   # array byte length does not match dtype x shape
    "run_id",          # message belongs to another run
    "value_range",     # action index out of its head's range, positive log-prob, negative version ...
    "non_finite",      # NaN/inf in a float array that must be finite
)

# Little-endian dtypes only; anything else (object, strings, complex, datetimes, big-endian) is refused.
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(code)
    for name, code in {
        "bool": "?", "uint8": "|u1", "int8": "|i1", "uint16": "<u2", "int16": "<i2", "uint32": "<u4",
        "int32": "<i4", "uint64": "<u8", "int64": "<i8", "float16": "<f2", "float32": "<f4", "float64": "<f8",
    }.items()
}
_DTYPE_NAMES = {dt: name for name, dt in DTYPES.items()}
MAX_NDIM = 8

# Hard upper bounds per message type (bytes). A chunk's own bound is tightened by its ChunkSpec.
LIMITS: dict[str, int] = {
    "chunk": 512 << 20,
    "weights": 1 << 30,
    "heartbeat": 64 << 10,
    "eval": 1 << 20,
    "control": 64 << 10,
    "run_config": 512 << 10,
}
MAX_SCALARS = 256      # entries in a scalar map (meta, counters, metrics, episode dicts)
MAX_STR = 1024         # characters in any string value


class WireError(Exception):
    """A message that cannot be accepted; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown WireError reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------------------------- arrays

def _dtype_name(dt: np.dtype, where: str) -> str:
    name = _DTYPE_NAMES.get(dt.newbyteorder("<") if dt.byteorder == ">" else dt)
    if name is None:
        raise WireError("dtype", f"{where}: dtype {dt} is not allowed on the wire")
    return name


def encode_array(arr: np.ndarray, where: str = "array") -> dict[str, Any]:
    arr = np.asarray(arr)
    name = _dtype_name(arr.dtype, where)
    if arr.ndim > MAX_NDIM:
        raise WireError("shape", f"{where}: {arr.ndim} dimensions > {MAX_NDIM}")
    # No-op for the usual little-endian C-contiguous case (np.ascontiguousarray would turn 0-d into 1-d).
    arr = np.asarray(arr, dtype=DTYPES[name])
    if not arr.flags.c_contiguous:
        arr = arr.copy(order="C")
    # A memoryview lets msgpack copy straight from the array into the packed buffer (one copy, not two).
    data = memoryview(arr.reshape(-1)).cast("B") if arr.size else b""
    return {"dtype": name, "shape": list(arr.shape), "data": data}


def decode_array(obj: Any, where: str) -> np.ndarray:
    if not isinstance(obj, dict):
        raise WireError("bad_field", f"{where}: expected an array map, got {type(obj).__name__}")
    if set(obj) != {"dtype", "shape", "data"}:
        raise WireError("bad_field", f"{where}: array map needs exactly dtype, shape, data")
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise WireError("dtype", f"{where}: dtype {str(name)[:32]!r} is not allowed on the wire")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(type(d) is int and 0 <= d < (1 << 40) for d in shape)):
        raise WireError("shape", f"{where}: bad shape {str(shape)[:64]}")
    if not isinstance(data, bytes):
        raise WireError("bad_field", f"{where}: data must be binary")
    dt = DTYPES[name]
    count = math.prod(shape)
    if count * dt.itemsize != len(data):
        raise WireError("size_mismatch",
                        f"{where}: {len(data)} bytes for shape {tuple(shape)} of {name} ({count * dt.itemsize} expected)")
    return np.frombuffer(data, dtype=dt).reshape(shape)


# --------------------------------------------------------------------------------------------- scalars

def _check_str(value: Any, where: str, max_len: int = MAX_STR) -> str:
    if not isinstance(value, str):
        raise WireError("bad_field", f"{where}: expected a string, got {type(value).__name__}")
    if len(value) > max_len:
        raise WireError("bad_field", f"{where}: string longer than {max_len}")
    return value


def _check_int(value: Any, where: str, lo: int | None = 0) -> int:
    if type(value) is not int:
        raise WireError("bad_field", f"{where}: expected an integer, got {type(value).__name__}")
    if lo is not None and value < lo:
        raise WireError("value_range", f"{where}: {value} < {lo}")
    return value


def _check_float(value: Any, where: str) -> float:
    if type(value) not in (int, float):
        raise WireError("bad_field", f"{where}: expected a number, got {type(value).__name__}")
    return float(value)


def _check_id(value: Any, where: str) -> str:
    value = _check_str(value, where, 64)
    if not keys.is_valid_id(value):
        raise WireError("bad_field", f"{where}: {value!r} is not a valid id ([A-Za-z0-9][A-Za-z0-9_.-]*)")
    return value


def _check_scalars(value: Any, where: str) -> dict[str, Any]:
    """A small flat map of str -> int/float/bool/str/None (meta, counters, metrics)."""
    if not isinstance(value, dict):
        raise WireError("bad_field", f"{where}: expected a map, got {type(value).__name__}")
    if len(value) > MAX_SCALARS:
        raise WireError("bad_field", f"{where}: more than {MAX_SCALARS} entries")
    for k, v in value.items():
        _check_str(k, f"{where} key", 128)
        if isinstance(v, str):
            _check_str(v, f"{where}[{k}]")
        elif v is not None and type(v) not in (int, float, bool):
            raise WireError("bad_field", f"{where}[{k}]: {type(v).__name__} is not a scalar")
    return value


def _plain(value: Any) -> Any:
    """numpy scalars -> Python scalars so msgpack can pack user-supplied metric maps."""
    if isinstance(value, np.generic):
        return value.item()
    return value


def _plain_map(m: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k): _plain(v) for k, v in m.items()}


# --------------------------------------------------------------------------------------------- spec

@dataclass(frozen=True, eq=False)
class HeadSpec:
    """One categorical action head: ``n`` choices, per-step action shape ``shape`` (e.g. ``(N,)`` attackers)."""

    n: int
    shape: tuple[int, ...] = ()


@dataclass(frozen=True, eq=False)
class ChunkSpec:
    """What a valid trajectory chunk of this run looks like (per-step shapes; T and B are prepended).

    obs[name]     (T+1, B, *shape) of dtype   -- includes the bootstrap observation after the last step
    hidden[name]  (B, *shape) float32         -- recurrent state entering step 0
    actions[head] (T, B, *head.shape) int64 in [0, head.n); logprobs[head] same shape, float32, <= 0
    values[name]  (T+1, B, *shape) float32    -- includes the bootstrap value
    rewards (T, B) float32; dones (T, B) bool (episode ended at step t); first (B,) bool (obs[0] starts one)
    extras[name]  (T, B, *shape) of dtype     -- e.g. the attacker actions actually applied
    """

    obs: Mapping[str, tuple[tuple[int, ...], Any]]
    heads: Mapping[str, HeadSpec]
    hidden: Mapping[str, tuple[int, ...]]
    values: Mapping[str, tuple[int, ...]] = field(default_factory=lambda: {"agent": ()})
    T: int = 150
    extras: Mapping[str, tuple[tuple[int, ...], Any]] = field(default_factory=dict)
    max_envs: int = 1024
    max_episodes: int = 4096
    check_finite: bool = True

    def __post_init__(self) -> None:
        # Normalise dtypes to the whitelisted little-endian ones once, so validation compares dtype objects.
        object.__setattr__(self, "obs", {k: (tuple(s), DTYPES[_dtype_name(np.dtype(d), k)])
                                         for k, (s, d) in self.obs.items()})
        object.__setattr__(self, "extras", {k: (tuple(s), DTYPES[_dtype_name(np.dtype(d), k)])
                                            for k, (s, d) in self.extras.items()})
        object.__setattr__(self, "hidden", {k: tuple(s) for k, s in self.hidden.items()})
        object.__setattr__(self, "values", {k: tuple(s) for k, s in self.values.items()})

    @classmethod
    def from_env(cls, obs_spec: Mapping[str, tuple[tuple[int, ...], Any]], head_sizes: Mapping[str, int],
                 num_attackers: int, T: int, hidden_size: int, *, agent_actions: int = 4,
                 attacker_heads: tuple[str, ...] | None = None,
                 extras: Mapping[str, tuple[tuple[int, ...], Any]] | None = None, **kw: Any) -> "ChunkSpec":
        """The spec of the two-player run: one agent head; attacker heads (pos/vol/cat) with one entry per
        attacker; one GRU state per player; agent value plus one value per attacker head (the paper's
        PositionCritic/VolumeCritic/CategoryCritic, summed by the learner)."""
        heads: dict[str, HeadSpec] = {"agent": HeadSpec(agent_actions)}
        hidden: dict[str, tuple[int, ...]] = {"agent": (hidden_size,)}
        values: dict[str, tuple[int, ...]] = {"agent": ()}
        if num_attackers > 0:
            names = tuple(head_sizes) if attacker_heads is None else attacker_heads
            for h in names:
                heads[h] = HeadSpec(int(head_sizes[h]), (num_attackers,))
                values[f"attacker_{h}"] = (num_attackers,)
            if names:
                hidden["attacker"] = (num_attackers, hidden_size)
        return cls(obs=dict(obs_spec), heads=heads, hidden=hidden, values=values, T=T,
                   extras=dict(extras or {}), **kw)

    def nbytes(self, num_envs: int) -> int:
        """Payload bytes of one chunk with ``num_envs`` environments (arrays only)."""
        T, B = self.T, num_envs
        total = sum((T + 1) * B * math.prod(s) * d.itemsize for s, d in self.obs.values())
        total += sum(B * math.prod(s) * 4 for s in self.hidden.values())
        total += sum(T * B * math.prod(h.shape) * (8 + 4) for h in self.heads.values())
        total += sum((T + 1) * B * math.prod(s) * 4 for s in self.values.values())
        total += sum(T * B * math.prod(s) * d.itemsize for s, d in self.extras.values())
        return total + T * B * 5 + B

    def max_bytes(self) -> int:
        # Arrays at max_envs, plus room for msgpack framing and the finished-episode metric dicts (~512 B each).
        return min(LIMITS["chunk"], self.nbytes(self.max_envs) + (64 << 10) + self.max_episodes * 512)


# --------------------------------------------------------------------------------------------- messages

class Message(abc.ABC):
    """Base of every wire message: ``TYPE`` names it on the wire, ``to_wire`` gives its plain msgpack map."""

    TYPE: ClassVar[str]

    @abc.abstractmethod
    def to_wire(self) -> dict[str, Any]:
        ...

    def encode(self) -> bytes:
        return encode(self)


M = TypeVar("M", bound=Message)


def _arrays(d: Mapping[str, np.ndarray], where: str) -> dict[str, Any]:
    return {str(k): encode_array(v, f"{where}[{k}]") for k, v in d.items()}


def _get_arrays(obj: dict, name: str, cap: int = 64) -> dict[str, np.ndarray]:
    value = obj[name]
    if not isinstance(value, dict) or len(value) > cap:
        raise WireError("bad_field", f"{name}: expected a map of at most {cap} arrays")
    out = {}
    for k, v in value.items():
        _check_str(k, f"{name} key", 128)
        out[k] = decode_array(v, f"{name}[{k}]")
    return out


@dataclass(eq=False)
class TrajectoryChunk(Message):
    """T steps of B environments from one worker, sampled with policy ``policy_version`` (see ChunkSpec)."""

    TYPE: ClassVar[str] = "chunk"
    run_id: str
    worker_id: str
    seq: int
    policy_version: int
    obs: dict[str, np.ndarray]
    hidden: dict[str, np.ndarray]
    actions: dict[str, np.ndarray]
    logprobs: dict[str, np.ndarray]
    values: dict[str, np.ndarray]
    rewards: np.ndarray
    dones: np.ndarray
    first: np.ndarray
    policy_epoch: int = 0
    """epoch of the learner whose weights sampled it (Weights.epoch): a chunk of another epoch is never used."""
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    created: float = field(default_factory=time.time)

    @property
    def T(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def B(self) -> int:
        return int(self.rewards.shape[1])

    @property
    def steps(self) -> int:
        return self.T * self.B

    def to_wire(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id, "worker_id": self.worker_id, "seq": int(self.seq),
            "policy_version": int(self.policy_version), "policy_epoch": int(self.policy_epoch),
            "obs": _arrays(self.obs, "obs"), "hidden": _arrays(self.hidden, "hidden"),
            "actions": _arrays(self.actions, "actions"), "logprobs": _arrays(self.logprobs, "logprobs"),
            "values": _arrays(self.values, "values"),
            "rewards": encode_array(self.rewards, "rewards"), "dones": encode_array(self.dones, "dones"),
            "first": encode_array(self.first, "first"), "extras": _arrays(self.extras, "extras"),
            "episodes": [_plain_map(e) for e in self.episodes], "created": float(self.created),
        }

    @classmethod
    def from_wire(cls, obj: dict, spec: ChunkSpec | None = None) -> "TrajectoryChunk":
        max_episodes = spec.max_episodes if spec else 1 << 16
        episodes = obj["episodes"]
        if not isinstance(episodes, list) or len(episodes) > max_episodes:
            raise WireError("bad_field", f"episodes: expected a list of at most {max_episodes} maps")
        chunk = cls(
            run_id=_check_id(obj["run_id"], "run_id"), worker_id=_check_id(obj["worker_id"], "worker_id"),
            seq=_check_int(obj["seq"], "seq"), policy_version=_check_int(obj["policy_version"], "policy_version"),
            policy_epoch=_check_int(obj["policy_epoch"], "policy_epoch"),
            obs=_get_arrays(obj, "obs"), hidden=_get_arrays(obj, "hidden"), actions=_get_arrays(obj, "actions"),
            logprobs=_get_arrays(obj, "logprobs"), values=_get_arrays(obj, "values"),
            rewards=decode_array(obj["rewards"], "rewards"), dones=decode_array(obj["dones"], "dones"),
            first=decode_array(obj["first"], "first"), extras=_get_arrays(obj, "extras"),
            episodes=[_check_scalars(e, f"episodes[{i}]") for i, e in enumerate(episodes)],
            created=_check_float(obj["created"], "created"),
        )
        validate_chunk(chunk, spec)
        return chunk


def _expect(arr: np.ndarray, where: str, shape: tuple[int, ...], dtype: np.dtype | None) -> None:
    if dtype is not None and arr.dtype != dtype:
        raise WireError("dtype", f"{where}: dtype {arr.dtype} but the run expects {dtype}")
    if arr.shape != shape:
        raise WireError("shape", f"{where}: shape {arr.shape} but the run expects {shape}")


def _same_keys(got: Mapping[str, Any], want: Mapping[str, Any], where: str) -> None:
    missing = sorted(set(want) - set(got))
    if missing:
        raise WireError("missing_field", f"{where}: missing {', '.join(missing)}")
    extra = sorted(set(got) - set(want))
    if extra:
        raise WireError("bad_field", f"{where}: unexpected {', '.join(extra)}")


def _finite(arr: np.ndarray, where: str) -> None:
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        raise WireError("non_finite", f"{where}: contains NaN or inf")


F32 = DTYPES["float32"]
I64 = DTYPES["int64"]
BOOL = DTYPES["bool"]


def validate_chunk(c: TrajectoryChunk, spec: ChunkSpec | None) -> None:
    """Shapes/dtypes/ranges against ``spec``; without a spec only internal T/B consistency is checked."""
    if c.rewards.ndim != 2:
        raise WireError("shape", f"rewards: expected (T, B), got shape {c.rewards.shape}")
    T, B = c.rewards.shape
    if T < 1 or B < 1:
        raise WireError("shape", f"rewards: empty chunk of shape {(T, B)}")
    if spec is None:
        for name, arr in c.obs.items():
            if arr.shape[:2] != (T + 1, B):
                raise WireError("shape", f"obs[{name}]: leading dims {arr.shape[:2]} != {(T + 1, B)}")
        for where, group, lead in (("actions", c.actions, (T, B)), ("logprobs", c.logprobs, (T, B)),
                                   ("values", c.values, (T + 1, B)), ("extras", c.extras, (T, B))):
            for name, arr in group.items():
                if arr.shape[:2] != lead:
                    raise WireError("shape", f"{where}[{name}]: leading dims {arr.shape[:2]} != {lead}")
        for name, arr in c.hidden.items():
            if arr.shape[:1] != (B,):
                raise WireError("shape", f"hidden[{name}]: leading dim {arr.shape[:1]} != {(B,)}")
        _expect(c.dones, "dones", (T, B), BOOL)
        _expect(c.first, "first", (B,), BOOL)
        return
    if T != spec.T:
        raise WireError("shape", f"chunk has T={T} steps but the run uses T={spec.T}")
    if B > spec.max_envs:
        raise WireError("shape", f"chunk has B={B} environments > max_envs={spec.max_envs}")
    _expect(c.rewards, "rewards", (T, B), F32)
    _expect(c.dones, "dones", (T, B), BOOL)
    _expect(c.first, "first", (B,), BOOL)
    _same_keys(c.obs, spec.obs, "obs")
    for name, (shape, dtype) in spec.obs.items():
        _expect(c.obs[name], f"obs[{name}]", (T + 1, B, *shape), dtype)
    _same_keys(c.hidden, spec.hidden, "hidden")
    for name, shape in spec.hidden.items():
        _expect(c.hidden[name], f"hidden[{name}]", (B, *shape), F32)
    _same_keys(c.actions, spec.heads, "actions")
    _same_keys(c.logprobs, spec.heads, "logprobs")
    for name, head in spec.heads.items():
        a, lp = c.actions[name], c.logprobs[name]
        _expect(a, f"actions[{name}]", (T, B, *head.shape), I64)
        _expect(lp, f"logprobs[{name}]", (T, B, *head.shape), F32)
        if a.size and (a.min() < 0 or a.max() >= head.n):
            raise WireError("value_range", f"actions[{name}]: index outside [0, {head.n})")
        if spec.check_finite:
            _finite(lp, f"logprobs[{name}]")
        if lp.size and lp.max() > 1e-4:
            raise WireError("value_range", f"logprobs[{name}]: positive log-probability")
    _same_keys(c.values, spec.values, "values")
    for name, shape in spec.values.items():
        _expect(c.values[name], f"values[{name}]", (T + 1, B, *shape), F32)
    _same_keys(c.extras, spec.extras, "extras")
    for name, (shape, dtype) in spec.extras.items():
        _expect(c.extras[name], f"extras[{name}]", (T, B, *shape), dtype)
    if spec.check_finite:
        _finite(c.rewards, "rewards")
        for group, where in ((c.values, "values"), (c.hidden, "hidden"), (c.obs, "obs"), (c.extras, "extras")):
            for name, arr in group.items():
                _finite(arr, f"{where}[{name}]")


@dataclass(eq=False)
class Weights(Message):
    """Versioned parameters: network name ("agent", "attacker") -> state dict as named numpy arrays.

    ``epoch`` counts the learner's starts (persisted in its checkpoint): a learner resumed from an older checkpoint
    publishes lower versions of a newer epoch, and receivers order weights by (epoch, version), see :meth:`newer`."""

    TYPE: ClassVar[str] = "weights"
    run_id: str
    version: int
    tensors: dict[str, dict[str, np.ndarray]]
    meta: dict[str, Any] = field(default_factory=dict)
    created: float = field(default_factory=time.time)
    epoch: int = 0

    def newer(self, epoch: int, version: int) -> bool:
        """These weights replace a receiver's (epoch, version): a newer epoch always, the same one by version."""
        return self.epoch > epoch or (self.epoch == epoch and self.version > version)

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "version": int(self.version), "epoch": int(self.epoch),
                "tensors": {net: _arrays(sd, f"tensors[{net}]") for net, sd in self.tensors.items()},
                "meta": _plain_map(self.meta), "created": float(self.created)}

    @classmethod
    def from_wire(cls, obj: dict, template: Mapping[str, Mapping[str, tuple[tuple[int, ...], Any]]] | None = None
                  ) -> "Weights":
        tensors = obj["tensors"]
        if not isinstance(tensors, dict) or len(tensors) > 16:
            raise WireError("bad_field", "tensors: expected a map of at most 16 networks")
        out: dict[str, dict[str, np.ndarray]] = {}
        for net, sd in tensors.items():
            _check_str(net, "tensors key", 64)
            out[net] = _get_arrays(tensors, net, cap=100_000)
            for name, arr in out[net].items():
                _finite(arr, f"tensors[{net}][{name}]")
        w = cls(run_id=_check_id(obj["run_id"], "run_id"), version=_check_int(obj["version"], "version"),
                epoch=_check_int(obj["epoch"], "epoch"), tensors=out, meta=_check_scalars(obj["meta"], "meta"),
                created=_check_float(obj["created"], "created"))
        if template is not None:
            _same_keys(w.tensors, template, "tensors")
            for net, names in template.items():
                _same_keys(w.tensors[net], names, f"tensors[{net}]")
                for name, (shape, dtype) in names.items():
                    _expect(w.tensors[net][name], f"tensors[{net}][{name}]", tuple(shape), np.dtype(dtype))
        return w

    def nbytes(self) -> int:
        return sum(a.nbytes for sd in self.tensors.values() for a in sd.values())


ROLES = ("sim_worker", "learner", "evaluator", "router", "cluster")
STATUSES = ("starting", "waiting_weights", "running", "evaluating", "stopping")


@dataclass(eq=False)
class Heartbeat(Message):
    """Periodic liveness + status of one service instance."""

    TYPE: ClassVar[str] = "heartbeat"
    run_id: str
    role: str
    id: str
    seq: int
    status: str = "running"
    policy_version: int = -1
    pid: int = 0
    host: str = ""
    metrics_port: int = 0
    counters: dict[str, Any] = field(default_factory=dict)
    time: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["counters"] = _plain_map(self.counters)
        return d

    @classmethod
    def from_wire(cls, obj: dict) -> "Heartbeat":
        role = _check_str(obj["role"], "role", 32)
        if role not in ROLES:
            raise WireError("bad_field", f"role: {role!r} is not one of {', '.join(ROLES)}")
        status = _check_str(obj["status"], "status", 32)
        if status not in STATUSES:
            raise WireError("bad_field", f"status: {status!r} is not one of {', '.join(STATUSES)}")
        return cls(run_id=_check_id(obj["run_id"], "run_id"), role=role, id=_check_id(obj["id"], "id"),
                   seq=_check_int(obj["seq"], "seq"), status=status,
                   policy_version=_check_int(obj["policy_version"], "policy_version", lo=-1),
                   pid=_check_int(obj["pid"], "pid"), host=_check_str(obj["host"], "host", 255),
                   metrics_port=_check_int(obj["metrics_port"], "metrics_port"),
                   counters=_check_scalars(obj["counters"], "counters"), time=_check_float(obj["time"], "time"))


@dataclass(eq=False)
class EvalResult(Message):
    """Scores of one policy version in one environment (clean or an attacker setting) on one split."""

    TYPE: ClassVar[str] = "eval"
    run_id: str
    policy_version: int
    split: str
    env: str
    episodes: int
    metrics: dict[str, Any]           # spl, success, r_mean, sspl, dtg, ... (means over episodes)
    variant: str = ""
    evaluator_id: str = ""
    time: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["metrics"] = _plain_map(self.metrics)
        return d

    @classmethod
    def from_wire(cls, obj: dict) -> "EvalResult":
        return cls(run_id=_check_id(obj["run_id"], "run_id"),
                   policy_version=_check_int(obj["policy_version"], "policy_version"),
                   split=_check_str(obj["split"], "split", 128), env=_check_str(obj["env"], "env", 128),
                   episodes=_check_int(obj["episodes"], "episodes"),
                   metrics=_check_scalars(obj["metrics"], "metrics"), variant=_check_str(obj["variant"], "variant", 128),
                   evaluator_id=_check_str(obj["evaluator_id"], "evaluator_id", 64), time=_check_float(obj["time"], "time"))


COMMANDS = ("stop", "eval", "checkpoint", "pause", "resume")


@dataclass(eq=False)
class Control(Message):
    """An operator/cluster command to one target ("all", a role, or an instance id)."""

    TYPE: ClassVar[str] = "control"
    run_id: str
    command: str
    target: str = "all"
    args: dict[str, Any] = field(default_factory=dict)
    seq: int = 0
    issued_at: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["args"] = _plain_map(self.args)
        return d

    @classmethod
    def from_wire(cls, obj: dict) -> "Control":
        command = _check_str(obj["command"], "command", 32)
        if command not in COMMANDS:
            raise WireError("bad_field", f"command: {command!r} is not one of {', '.join(COMMANDS)}")
        return cls(run_id=_check_id(obj["run_id"], "run_id"), command=command,
                   target=_check_id(obj["target"], "target"), args=_check_scalars(obj["args"], "args"),
                   seq=_check_int(obj["seq"], "seq"), issued_at=_check_float(obj["issued_at"], "issued_at"))


MAX_CONFIG = 256 << 10  # characters of a run's JSON configuration


@dataclass(eq=False)
class RunConfig(Message):
    """The run's resolved configuration as JSON text (``to_dict`` of the learner's config dataclass): everything a
    stateless worker or evaluator needs to build the same environments and networks. Served by the learner on the
    ``config`` queryable; the receiver validates the content with its own dataclass (``config.from_dict``)."""

    TYPE: ClassVar[str] = "run_config"
    run_id: str
    config: str
    created: float = field(default_factory=time.time)

    def to_wire(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "config": self.config, "created": float(self.created)}

    @classmethod
    def from_wire(cls, obj: dict) -> "RunConfig":
        text = _check_str(obj["config"], "config", MAX_CONFIG)
        try:
            parsed = json.loads(text)
        except ValueError:
            raise WireError("bad_field", "config: not JSON text") from None
        if not isinstance(parsed, dict):
            raise WireError("bad_field", "config: JSON text must hold an object")
        return cls(run_id=_check_id(obj["run_id"], "run_id"), config=text,
                   created=_check_float(obj["created"], "created"))

    def data(self) -> dict[str, Any]:
        return json.loads(self.config)


MESSAGE_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (TrajectoryChunk, Weights, Heartbeat, EvalResult, Control,
                                                                RunConfig)}


def _fields(cls: type[Message]) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]


_FIELDS = {tag: _fields(cls) for tag, cls in MESSAGE_TYPES.items()}


# --------------------------------------------------------------------------------------------- codec

def encode(msg: Message) -> bytes:
    body = msg.to_wire()
    body["v"] = SCHEMA_VERSION
    body["type"] = msg.TYPE
    data = msgpack.packb(body, use_bin_type=True)
    if len(data) > LIMITS[msg.TYPE]:
        raise WireError("too_large", f"{msg.TYPE} of {len(data)} bytes > limit {LIMITS[msg.TYPE]}")
    return data


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh here
    if callable(to_bytes):
        return to_bytes()
    raise WireError("malformed", f"payload of type {type(data).__name__} is not bytes")


def decode(data: Any, expect: type[M] | None = None, *, spec: ChunkSpec | None = None, run_id: str | None = None,
           template: Mapping[str, Mapping[str, tuple[tuple[int, ...], Any]]] | None = None) -> M:
    """Bytes -> message. ``expect`` pins the type; ``spec`` validates chunks, ``template`` weights; ``run_id``
    rejects messages of other runs. Raises WireError (never anything else) on bad input."""
    data = _as_bytes(data)
    limit = spec.max_bytes() if (spec is not None and expect in (None, TrajectoryChunk)) else (
        LIMITS[expect.TYPE] if expect is not None else max(LIMITS.values()))
    if len(data) > limit:
        raise WireError("too_large", f"{len(data)} bytes > limit {limit}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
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
    if cls.TYPE != "chunk" and len(data) > LIMITS[cls.TYPE]:
        raise WireError("too_large", f"{tag} of {len(data)} bytes > limit {LIMITS[cls.TYPE]}")
    want = _FIELDS[tag]
    _same_keys(obj, want, tag)
    try:
        if cls is TrajectoryChunk:
            msg = TrajectoryChunk.from_wire(obj, spec)
        elif cls is Weights:
            msg = Weights.from_wire(obj, template)
        else:
            msg = cls.from_wire(obj)  # type: ignore[attr-defined]
    except WireError:
        raise
    except Exception as exc:  # defensive: any slip in validation must still be a counted rejection
        raise WireError("bad_field", f"{tag}: {type(exc).__name__}: {str(exc)[:200]}") from None
    if run_id is not None and msg.run_id != run_id:  # type: ignore[attr-defined]
        raise WireError("run_id", f"message of run {msg.run_id!r}, this is run {run_id!r}")  # type: ignore[attr-defined]
    return msg  # type: ignore[return-value]
