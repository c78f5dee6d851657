"""Model weights survive torch -> wire -> torch exactly; a mismatched architecture is a WireError."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import nn

from saavn_common.rl.networks import load_arrays, module_arrays, template
from saavn_common.bus.wire import Weights, WireError, decode, encode


def net(hidden: int = 8) -> nn.Module:
    torch.manual_seed(hidden)
    return nn.Sequential(nn.Linear(4, hidden), nn.GRU(hidden, hidden), nn.BatchNorm1d(hidden))


def test_round_trip_into_another_module():
    src, dst = net(), net()
    dst[0].weight.data.zero_()
    msg = decode(encode(Weights(run_id="r", version=3, tensors={"agent": module_arrays(src)})), Weights,
                 template={"agent": template(src)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "non-writable array" warning from torch
        load_arrays(dst, msg.tensors["agent"])
    for (k, a), b in zip(src.state_dict().items(), dst.state_dict().values()):
        assert torch.equal(a, b), k
    assert dst[2].num_batches_tracked.dtype == torch.int64


def test_mismatched_architecture_is_refused():
    arrays = module_arrays(net(8))
    with pytest.raises(WireError) as ei:
        load_arrays(net(16), arrays)
    assert ei.value.reason == "shape"
    arrays.pop("0.bias")
    with pytest.raises(WireError) as ei:
        load_arrays(net(8), arrays)
    assert ei.value.reason == "missing_field"
    with pytest.raises(WireError) as ei:
        decode(encode(Weights(run_id="r", version=1, tensors={"agent": module_arrays(net(16))})), Weights,
               template={"agent": template(net(8))})
    assert ei.value.reason == "shape"
    assert isinstance(np.asarray(module_arrays(net())["0.weight"]), np.ndarray)
