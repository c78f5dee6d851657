"""Restricted unpickling: SoundSpaces ships graph.pkl and scene_observations/*.pkl, and loading a pickle runs code.

Only the classes those files need are admitted (networkx graph and view classes, numpy arrays/scalars/dtypes,
builtin containers); anything else is refused with a DataError naming the file and the class.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

from ..errors import DataError

_ALLOWED: dict[str, set[str]] = {
    "builtins": {"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes",
                 "bytearray", "bool", "object", "slice", "range"},
    "collections": {"OrderedDict", "defaultdict"},
    "copyreg": {"_reconstructor"},
    "_codecs": {"encode"},  # protocol 0/1 bytes payloads
    "numpy": {"ndarray", "dtype", "float64", "float32", "int64", "int32", "uint8", "bool_"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.numeric": {"_frombuffer"},
    "numpy.dtypes": {"Float64DType", "Float32DType", "Int64DType", "Int32DType", "UInt8DType", "BoolDType"},
    "networkx.classes.graph": {"Graph"},
    "networkx.classes.reportviews": {"NodeView", "NodeDataView", "EdgeView", "EdgeDataView", "DegreeView"},
    "networkx.classes.coreviews": {"AtlasView", "AdjacencyView"},
}
# Pickles written by numpy < 2 name numpy.core.*; numpy 2 moved it to numpy._core.
# Protocol-0/1 pickles name Python 2 modules (copy_reg, __builtin__).
_RENAMES = {"numpy.core.multiarray": "numpy._core.multiarray", "numpy.core.numeric": "numpy._core.numeric",
            "copy_reg": "copyreg", "__builtin__": "builtins"}


class RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str) -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        module = _RENAMES.get(module, module)
        if name in _ALLOWED.get(module, ()):
            return super().find_class(module, name)
        raise DataError(f"{self._source}: refusing to unpickle {module}.{name} (not an allowed class)")


def safe_load(path: str | Path) -> Any:
    """Unpickle ``path`` admitting only the allowed classes; DataError on refusal or corruption."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise DataError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return safe_loads(data, str(p))


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    try:
        return RestrictedUnpickler(io.BytesIO(data), source).load()
    except DataError:
        raise
    except Exception as exc:  # corrupt/truncated pickles raise many types
        raise DataError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from None
