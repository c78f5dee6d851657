"""Command-line options of the services, declared once as a dataclass (a docstring per field).

The same dataclass gives a service its ``argparse`` flags (``add_options``: ``--field-name``, the field docstring as
``--help`` text), the parsed and range-checked value (``from_args``) and the command line that starts it
(``to_argv``: what ``saavn up`` and deploy/ run), so the three can not drift apart.

Conventions: a field without a default is a required flag; ``bool`` fields default to False and are switches;
``list[str]`` fields repeat (``--set a=1 --set b=2``); ``X | None = None`` means "off / not given"; ranges are
``_ranges: ClassVar[dict[str, (lo, hi)]]`` as in the run config.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, TypeVar, get_args, get_origin

from .config import field_docs
from .errors import ConfigError

O = TypeVar("O")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _docs(cls: type) -> dict[str, str]:
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # a subclass's docstring wins
        if dataclasses.is_dataclass(klass):
            docs.update(field_docs(klass))
    return docs


def _scalar(tp: Any) -> Any:
    """int | None -> int; Path -> Path; list[str] -> str."""
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    if get_origin(tp) is list:
        return get_args(tp)[0]
    return tp


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type,
                skip: tuple[str, ...] = ()) -> None:
    """One flag per init field of the options dataclass ``cls``."""
    hints, docs = typing.get_type_hints(cls), _docs(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.name in skip or f.name.startswith("_"):
            continue
        tp, helptext = hints[f.name], docs.get(f.name, "")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING  # type: ignore
        if tp is bool:
            parser.add_argument(flag(f.name), dest=f.name, action="store_true", help=helptext)
        elif get_origin(tp) is list:
            parser.add_argument(flag(f.name), dest=f.name, action="append", default=None, type=_scalar(tp),
                                metavar=f.name.upper(), help=helptext + " (repeatable)")
        else:
            default = None if required else f.default
            # a docstring that already says its default ("default $SAAVN_RUN_ID or 'default'") is not repeated
            said = "default" in helptext.lower()
            shown = "" if required or default is None or said else f" (default {default})"
            parser.add_argument(flag(f.name), dest=f.name, type=_scalar(tp), required=required, default=default,
                                metavar=f.name.upper(), help=helptext + shown)


def from_args(cls: type[O], args: argparse.Namespace, **extra: Any) -> O:
    """The options from parsed flags (plus ``extra`` fields set by the caller); ConfigError names the flag."""
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.init and hasattr(args, f.name):
            value = getattr(args, f.name)
            if value is None and f.default_factory is not dataclasses.MISSING:  # an unrepeated list flag
                continue
            kw[f.name] = value
    kw.update(extra)
    opts = cls(**kw)
    check_ranges(opts)
    return opts


def check_ranges(opts: Any) -> None:
    for name, (lo, hi) in getattr(type(opts), "_ranges", {}).items():
        v = getattr(opts, name)
        if v is not None and ((lo is not None and v < lo) or (hi is not None and v > hi)):
            bounds = f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"in {lo}..{hi}"
            raise ConfigError(f"{flag(name)} must be {bounds} (got {v})")


def to_argv(opts: Any) -> list[str]:
    """The flags that reproduce ``opts`` (fields left at their default are omitted)."""
    argv: list[str] = []
    for f in dataclasses.fields(opts):
        if not f.init or f.name.startswith("_"):
            continue
        v = getattr(opts, f.name)
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)  # type: ignore
        if v == default or v is None:
            continue
        if isinstance(v, bool):
            argv += [flag(f.name)] if v else []
        elif isinstance(v, list):
            for item in v:
                argv += [flag(f.name), str(item)]
        else:
            argv += [flag(f.name), str(v)]
    return argv
