"""torch modules <-> the named numpy arrays of a wire ``Weights`` message (torch stays out of wire.py)."""

from __future__ import annotations

import warnings
from typing import Mapping

import numpy as np
import torch
from torch import nn

from .wire import DTYPES, WireError


def module_arrays(module: nn.Module) -> dict[str, np.ndarray]:
    """A module's state dict as contiguous CPU numpy arrays (bfloat16, absent from numpy, travels as float32)."""
    out: dict[str, np.ndarray] = {}
    for name, t in module.state_dict().items():
        t = t.detach()
        if t.dtype == torch.bfloat16:
            t = t.float()
        out[name] = t.cpu().contiguous().numpy()
    return out


def template(module: nn.Module) -> dict[str, tuple[tuple[int, ...], str]]:
    """The (shape, dtype) of every entry, for ``wire.decode(..., template={net: template(module)})``."""
    return {k: (tuple(a.shape), a.dtype.name) for k, a in module_arrays(module).items()}


def load_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy received arrays into ``module`` in place (same device/dtype as its parameters); a name or shape
    mismatch raises WireError so a worker rejects weights of another architecture instead of crashing."""
    state = module.state_dict()
    missing, extra = sorted(set(state) - set(arrays)), sorted(set(arrays) - set(state))
    if missing or extra:
        raise WireError("missing_field" if missing else "bad_field",
                        f"weights do not fit the model: missing {missing[:5]}, unexpected {extra[:5]}")
    with torch.no_grad(), warnings.catch_warnings():
        # np.frombuffer views are read-only; torch warns on wrapping them, but copy_ only reads the source,
        # so wrapping without a writable copy is safe and saves one copy of every tensor.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        for name, dst in state.items():
            src = arrays[name]
            if tuple(src.shape) != tuple(dst.shape):
                raise WireError("shape", f"weights[{name}]: shape {tuple(src.shape)} != model {tuple(dst.shape)}")
            if src.dtype not in DTYPES.values():
                raise WireError("dtype", f"weights[{name}]: dtype {src.dtype} not allowed")
            dst.copy_(torch.as_tensor(np.asarray(src)).to(dst.dtype), non_blocking=False)
