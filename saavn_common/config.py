"""Config machinery shared by every component: dataclasses with a docstring per field.

Each component declares its own ``@dataclass`` (fields documented CleanRL-style by a string literal right after the
field); :class:`saavn_common.run_config.RunConfig` composes them into the one config of a run.  This module loads such
a dataclass from a YAML/TOML file, applies ``key.sub=value`` command-line overrides and validates everything with
one-line errors that name the key (unknown key, wrong type, out-of-range value).

Ranges are declared per class as ``_ranges: ClassVar[dict[str, tuple[lo, hi]]]`` (either bound may be ``None``);
choices are declared with ``typing.Literal``.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import json
import textwrap
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

from .errors import ConfigError

T = TypeVar("T")


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass: the string literal right after each annotated field."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:]):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check/convert one value against a field type; raise ConfigError naming ``key``."""
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return _coerce_dataclass(value, tp, key)
    kind = _BY_ORIGIN.get(get_origin(tp)) or (_BY_TYPE.get(tp) if isinstance(tp, type) else None)
    if kind is not None:
        return kind(value, tp, key)
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"config key '{key}': expected {_type_name(tp)}, got {value!r}")
    return value


# --- one coercer per kind of field type: (value, type, key) -> the value, or ConfigError naming the key ----------
def _coerce_dataclass(value: Any, tp: Any, key: str) -> Any:
    if isinstance(value, tp):
        return value
    if not isinstance(value, dict):
        raise ConfigError(f"config key '{key}': expected a table/mapping, got {type(value).__name__}")
    return from_dict(tp, value, prefix=key + ".")


def _coerce_literal(value: Any, tp: Any, key: str) -> Any:
    choices = get_args(tp)
    if value not in choices:
        raise ConfigError(f"config key '{key}': {value!r} is not one of {', '.join(map(repr, choices))}")
    return value


def _coerce_union(value: Any, tp: Any, key: str) -> Any:
    """The first member type that accepts the value (None only where the union allows it)."""
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _coerce(value, arg, key)
        except ConfigError as exc:
            errors.append(str(exc))
    raise ConfigError(errors[0] if len(errors) == 1 else f"config key '{key}': {value!r} matches none of {tp}")


def _coerce_sequence(value: Any, tp: Any, key: str) -> Any:
    """``list[X]`` / ``tuple[X, ...]`` item by item, ``tuple[X, Y]`` position by position."""
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"config key '{key}': expected a list, got {type(value).__name__}")
    origin, args = get_origin(tp), get_args(tp)
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"config key '{key}': expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    item = args[0] if args else Any
    out = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    return tuple(out) if origin is tuple else out


def _coerce_mapping(value: Any, tp: Any, key: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"config key '{key}': expected a mapping, got {type(value).__name__}")
    return dict(value)


def _coerce_bool(value: Any, tp: Any, key: str) -> Any:
    if isinstance(value, bool):
        return value
    raise ConfigError(f"config key '{key}': expected true/false, got {value!r}")


def _coerce_int(value: Any, tp: Any, key: str) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")


def _coerce_float(value: Any, tp: Any, key: str) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, str):  # YAML 1.1 leaves "1e-4" a string
        try:
            return float(value)
        except ValueError:
            pass
    raise ConfigError(f"config key '{key}': expected a number, got {value!r}")


def _coerce_str(value: Any, tp: Any, key: str) -> Any:
    if isinstance(value, str):
        return value
    raise ConfigError(f"config key '{key}': expected a string, got {value!r}")


_BY_ORIGIN = {Literal: _coerce_literal, typing.Union: _coerce_union, types.UnionType: _coerce_union,
              list: _coerce_sequence, tuple: _coerce_sequence, dict: _coerce_mapping}
_BY_TYPE = {bool: _coerce_bool, int: _coerce_int, float: _coerce_float, str: _coerce_str}


def _check_ranges(obj: Any, prefix: str) -> None:
    ranges: dict[str, tuple[Any, Any]] = getattr(type(obj), "_ranges", {})
    for name, (lo, hi) in ranges.items():
        v = getattr(obj, name)
        if v is None:
            continue
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_s = "-inf" if lo is None else lo
            hi_s = "inf" if hi is None else hi
            raise ConfigError(f"config key '{prefix}{name}': {v!r} is out of range [{lo_s}, {hi_s}]")


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build ``cls`` from a (possibly partial) nested dict, validating every key."""
    if not isinstance(data, dict):
        raise ConfigError(f"config '{prefix or cls.__name__}': expected a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown config key '{prefix}{key}' (known: {known})")
        kwargs[key] = _coerce(value, hints[key], prefix + key)
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config '{prefix or cls.__name__}': {exc}") from None
    _check_ranges(obj, prefix)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (JSON/YAML-serialisable) of a config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def flat_keys(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as dotted keys (``{"ppo": {"lr": 1}}`` -> ``{"ppo.lr": 1}``), the ``--set`` spelling."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(flat_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _parse_scalar(text: str) -> Any:
    """Command-line value → Python: YAML scalars (1e-4, true, null, [1, 2]) with strings as fallback."""
    for conv in (int, float):  # YAML 1.1 reads "1e-4" as a string
        try:
            return conv(text)
        except ValueError:
            pass
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def read_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML (.yaml/.yml), TOML (.toml) or JSON config file into a dict."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    text = p.read_text()
    try:
        if p.suffix == ".toml":
            data = tomllib.loads(text)
        elif p.suffix == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text) or {}
    except (yaml.YAMLError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"config file {p}: cannot parse: {first}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p}: top level must be a mapping")
    return data


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` overrides to a nested dict (returns a new dict)."""
    out = json.loads(json.dumps(data))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key.sub=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"override '{item}': '{part}' is not a section")
            node = nxt
        node[parts[-1]] = _parse_scalar(raw)
    return out


def load(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None,
         base: dict[str, Any] | None = None) -> T:
    """Defaults ← ``base`` ← file ← overrides, validated into ``cls``."""
    data: dict[str, Any] = json.loads(json.dumps(base or {}))
    if path is not None:
        data = _deep_merge(data, read_file(path))
    data = apply_overrides(data, overrides or [])
    return from_dict(cls, data)


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key, default, doc) rows for every field, nested sections flattened — for ``saavn config show``."""
    rows: list[tuple[str, str, str]] = []
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    default = cls()
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, prefix + f.name + "."))
        else:
            rows.append((prefix + f.name, repr(getattr(default, f.name)), docs.get(f.name, "")))
    return rows
