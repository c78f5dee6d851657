"""The wire's primitives: typed numpy array buffers, checked scalars and the closed set of rejection reasons.

Arrays travel as ``{"dtype": <name>, "shape": [..], "data": <bin>}`` with little-endian data and a dtype whitelist;
decoding wraps the received bytes (or, for weights, a read-only view into the payload: ``zerocopy.py``) with
``np.frombuffer``: no copy beyond msgpack's own, and the arrays are read-only.
Also the chunk schema: the array names and layouts of a trajectory chunk and the per-run :class:`ChunkSpec` its
shapes are checked against. The messages built from these live in ``wire.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from . import keys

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

# The learner's refusals of chunks that decode fine (services/learner/lives.py), same metric label.
LIFE_REASONS: tuple[str, ...] = (
    "unknown_life",    # a chunk whose token no join of this learner life granted (forged, or a bug)
    "seq_jump",        # a sequence number too far past its life's last one (refused, never adopted)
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

# A chunk may never exceed this, whatever its ChunkSpec says (each message's own bound: its LIMIT, wire.py).
CHUNK_LIMIT = 512 << 20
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

def dtype_name(dt: np.dtype, where: str) -> str:
    name = _DTYPE_NAMES.get(dt.newbyteorder("<") if dt.byteorder == ">" else dt)
    if name is None:
        raise WireError("dtype", f"{where}: dtype {dt} is not allowed on the wire")
    return name


def encode_array(arr: np.ndarray, where: str = "array") -> dict[str, Any]:
    arr = np.asarray(arr)
    name = dtype_name(arr.dtype, where)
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
    if not isinstance(data, (bytes, memoryview)):  # memoryview: zerocopy.unpack_views (read-only)
        raise WireError("bad_field", f"{where}: data must be binary")
    dt = DTYPES[name]
    count = math.prod(shape)
    if count * dt.itemsize != len(data):
        raise WireError("size_mismatch",
                        f"{where}: {len(data)} bytes for shape {tuple(shape)} of {name} ({count * dt.itemsize} expected)")
    return np.frombuffer(data, dtype=dt).reshape(shape)


# --------------------------------------------------------------------------------------------- scalars

def check_str(value: Any, where: str, max_len: int = MAX_STR) -> str:
    if not isinstance(value, str):
        raise WireError("bad_field", f"{where}: expected a string, got {type(value).__name__}")
    if len(value) > max_len:
        raise WireError("bad_field", f"{where}: string longer than {max_len}")
    return value


def check_int(value: Any, where: str, lo: int | None = 0) -> int:
    if type(value) is not int:
        raise WireError("bad_field", f"{where}: expected an integer, got {type(value).__name__}")
    if lo is not None and value < lo:
        raise WireError("value_range", f"{where}: {value} < {lo}")
    return value


def check_float(value: Any, where: str) -> float:
    if type(value) not in (int, float):
        raise WireError("bad_field", f"{where}: expected a number, got {type(value).__name__}")
    return float(value)


def check_id(value: Any, where: str) -> str:
    value = check_str(value, where, 64)
    if not keys.is_valid_id(value):
        raise WireError("bad_field", f"{where}: {value!r} is not a valid id ([A-Za-z0-9][A-Za-z0-9_.-]*)")
    return value


def check_scalars(value: Any, where: str) -> dict[str, Any]:
    """A small flat map of str -> int/float/bool/str/None (meta, counters, metrics)."""
    if not isinstance(value, dict):
        raise WireError("bad_field", f"{where}: expected a map, got {type(value).__name__}")
    if len(value) > MAX_SCALARS:
        raise WireError("bad_field", f"{where}: more than {MAX_SCALARS} entries")
    for k, v in value.items():
        check_str(k, f"{where} key", 128)
        if isinstance(v, str):
            check_str(v, f"{where}[{k}]")
        elif v is not None and type(v) not in (int, float, bool):
            raise WireError("bad_field", f"{where}[{k}]: {type(v).__name__} is not a scalar")
    return value


def _plain(value: Any) -> Any:
    """numpy scalars -> Python scalars so msgpack can pack user-supplied metric maps."""
    if isinstance(value, np.generic):
        return value.item()
    return value


def plain_map(m: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k): _plain(v) for k, v in m.items()}


def expect(arr: np.ndarray, where: str, shape: tuple[int, ...], dtype: np.dtype | None) -> None:
    if dtype is not None and arr.dtype != dtype:
        raise WireError("dtype", f"{where}: dtype {arr.dtype} but the run expects {dtype}")
    if arr.shape != shape:
        raise WireError("shape", f"{where}: shape {arr.shape} but the run expects {shape}")


def same_keys(got: Mapping[str, Any], want: Mapping[str, Any], where: str) -> None:
    missing = sorted(set(want) - set(got))
    if missing:
        raise WireError("missing_field", f"{where}: missing {', '.join(missing)}")
    extra = sorted(set(got) - set(want))
    if extra:
        raise WireError("bad_field", f"{where}: unexpected {', '.join(extra)}")


def finite(arr: np.ndarray, where: str) -> None:
    if arr.dtype.kind != "f" or not arr.size:
        return
    if arr.dtype.itemsize == 2:  # float16: numpy's half min/max are scalar loops; all-ones exponent = inf/NaN
        bad = bool(((arr.view(np.uint16) & 0x7C00) == 0x7C00).any())
    else:  # min/max propagate NaN and show +-inf: two allocation-free SIMD passes instead of an isfinite mask
        bad = not (math.isfinite(arr.min()) and math.isfinite(arr.max()))
    if bad:
        raise WireError("non_finite", f"{where}: contains NaN or inf")


def arrays_map(d: Mapping[str, np.ndarray], where: str) -> dict[str, Any]:
    return {str(k): encode_array(v, f"{where}[{k}]") for k, v in d.items()}


def get_arrays(obj: dict, name: str, cap: int = 64) -> dict[str, np.ndarray]:
    value = obj[name]
    if not isinstance(value, dict) or len(value) > cap:
        raise WireError("bad_field", f"{name}: expected a map of at most {cap} arrays")
    out = {}
    for k, v in value.items():
        check_str(k, f"{name} key", 128)
        out[k] = decode_array(v, f"{name}[{k}]")
    return out


# --------------------------------------------------------------------------------------------- chunk schema

F32, I64, BOOL = DTYPES["float32"], DTYPES["int64"], DTYPES["bool"]

# Every non-observation array of a chunk: name -> (leading axes, dtype). "T": (T, B, ...), "B": (B, ...).
# The names are the fields of rl.trajectory.Batch; observations are (T+1, B, ...) (the bootstrap one last).
AGENT_ARRAYS: dict[str, tuple[str, np.dtype]] = {
    "masks": ("T", F32),             # 0.0 where obs[t] starts a new episode
    "rewards": ("T", F32),           # agent reward r_t after step t (the attacker's is −r_t)
    "dones": ("T", BOOL),            # the episode ended after step t
    "agent_hidden0": ("B", F32),     # agent GRU state before step 0
    "agent_action": ("T", I64),
    "agent_logp": ("T", F32),        # behaviour log-prob log μ(a_t|s_t)
    "agent_value": ("T", F32),       # V_old(s_t)
    "agent_bootstrap": ("B", F32),   # V_old(s_T)
}
ATTACKER_ARRAYS: dict[str, tuple[str, np.dtype]] = {
    "attacker_hidden0": ("B", F32),        # (B, N, H)
    "attacker_action": ("T", I64),         # (T, B, N, 3) applied (pos, vol index, cat index)
    "attacker_prev_action": ("T", I64),    # previous applied action, −1 at an episode start
    "attacker_logp": ("T", F32),           # per-head behaviour log-probs
    "attacker_value": ("T", F32),          # per-head critics V^pos, V^vol, V^cat
    "attacker_bootstrap": ("B", F32),      # (B, N, 3)
}
CHUNK_ARRAYS = {**AGENT_ARRAYS, **ATTACKER_ARRAYS}


@dataclass(frozen=True, eq=False)
class ChunkSpec:
    """What a valid trajectory chunk of this run looks like (per-env shapes; T and B are prepended)."""

    obs: Mapping[str, tuple[tuple[int, ...], Any]]
    """observation name -> (per-step shape, dtype)."""
    T: int
    """rollout length (steps per chunk)."""
    hidden_size: int
    """GRU state size of each player (0 for feed-forward policies)."""
    num_attackers: int = 0
    """N; 0 = no attacker arrays."""
    head_sizes: tuple[int, ...] = ()
    """choices of the attacker heads (pos, vol, cat), in that order."""
    agent_actions: int = 4
    reward_bound: float | None = None
    """|r_t| can not exceed this under the run's reward definition (None: unchecked)."""
    max_envs: int = 1024
    max_episodes: int = 4096
    check_finite: bool = True

    def __post_init__(self) -> None:
        # Normalise dtypes to the whitelisted little-endian ones once, so validation compares dtype objects.
        object.__setattr__(self, "obs", {k: (tuple(s), DTYPES[dtype_name(np.dtype(d), k)])
                                         for k, (s, d) in self.obs.items()})
        object.__setattr__(self, "head_sizes", tuple(int(n) for n in self.head_sizes))

    def shape(self, name: str) -> tuple[int, ...]:
        """Per-env shape of one array (after its leading T/B axes)."""
        N, H = self.num_attackers, self.hidden_size
        if name == "agent_hidden0":
            return (H,)
        if name == "attacker_hidden0":
            return (N, H)
        return (N, len(self.head_sizes)) if name.startswith("attacker_") else ()

    def arrays(self) -> dict[str, tuple[str, np.dtype]]:
        return CHUNK_ARRAYS if self.num_attackers else AGENT_ARRAYS

    def full_shape(self, name: str, B: int) -> tuple[int, ...]:
        lead = (self.T, B) if self.arrays()[name][0] == "T" else (B,)
        return (*lead, *self.shape(name))

    def empty(self, B: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Zeroed (obs, arrays) of a B-env chunk: what a rollout storage fills in place."""
        obs = {k: np.zeros((self.T + 1, B, *s), d) for k, (s, d) in self.obs.items()}
        return obs, {k: np.zeros(self.full_shape(k, B), d) for k, (_, d) in self.arrays().items()}

    def example(self, B: int, seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Random but valid (obs, arrays) of a B-env chunk (benchmarks, tests, fuzzing)."""
        rng = np.random.default_rng(seed)
        obs = {k: rng.random((self.T + 1, B, *s)).astype(d) for k, (s, d) in self.obs.items()}
        arrays = {}
        for k, (_, d) in self.arrays().items():
            shape = self.full_shape(k, B)
            if k in ("masks", "dones"):
                v = rng.random(shape) < (0.9 if k == "masks" else 0.1)
            elif k == "agent_action":
                v = rng.integers(0, self.agent_actions, shape)
            elif k in ("attacker_action", "attacker_prev_action"):
                v = rng.integers(0, np.asarray(self.head_sizes), shape)  # per head, along the last axis
            else:
                v = -rng.random(shape) if k.endswith("_logp") else rng.standard_normal(shape)
            arrays[k] = np.asarray(v).astype(d)
        return obs, arrays

    def nbytes(self, B: int) -> int:
        """Payload bytes of one chunk with ``B`` environments (arrays only)."""
        total = sum((self.T + 1) * B * math.prod(s) * d.itemsize for s, d in self.obs.values())
        return total + sum(math.prod(self.full_shape(k, B)) * d.itemsize for k, (_, d) in self.arrays().items())

    def max_bytes(self) -> int:
        # Arrays at max_envs, plus room for msgpack framing and the finished-episode metric dicts (~512 B each).
        return min(CHUNK_LIMIT, self.nbytes(self.max_envs) + (64 << 10) + self.max_episodes * 512)


def one_of(value: Any, where: str, allowed: tuple[str, ...]) -> str:
    value = check_str(value, where, 32)
    if value not in allowed:
        raise WireError("bad_field", f"{where}: {value!r} is not one of {', '.join(allowed)}")
    return value


NARROWS = {DTYPES["float16"]: DTYPES["float32"]}
"""wire dtype -> the parameter dtype it may stand for in weights (``dist.weights_dtype = "float16"``)."""


def check_template(tensors: Mapping[str, Mapping[str, np.ndarray]],
                   template: Mapping[str, Mapping[str, tuple[tuple[int, ...], Any]]]) -> None:
    """Weights hold exactly the template's networks and parameters, each of its shape and dtype (float16 on the
    wire stands for a float32 parameter)."""
    same_keys(tensors, template, "tensors")
    for net, names in template.items():
        same_keys(tensors[net], names, f"tensors[{net}]")
        for name, (shape, dtype) in names.items():
            arr, want = tensors[net][name], np.dtype(dtype)
            if want == NARROWS.get(arr.dtype):
                want = arr.dtype
            expect(arr, f"tensors[{net}][{name}]", tuple(shape), want)
