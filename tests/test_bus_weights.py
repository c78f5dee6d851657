"""Model weights survive torch -> wire -> torch exactly; a mismatched architecture is a WireError."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from saavn_common.rl.networks import load_arrays, module_arrays, template
from saavn_common.bus.wire import Weights, WireError, decode, encode
from saavn_common.errors import ConfigError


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


def test_float16_on_the_wire_round_trips_within_half_precision():
    src, dst = net(32), net(32)
    with torch.no_grad():
        src[0].weight[0, 0] = 1e6  # beyond float16: that entry stays float32
    arrays = module_arrays(src, "float16")
    assert arrays["0.weight"].dtype == np.float32 and arrays["0.bias"].dtype == np.float16
    assert arrays["2.num_batches_tracked"].dtype == np.int64  # only float32 entries narrow
    data = encode(Weights(run_id="r", version=1, tensors={"agent": arrays}))
    assert len(data) < len(encode(Weights(run_id="r", version=1, tensors={"agent": module_arrays(src)})))
    msg = decode(data, Weights, template={"agent": template(dst)})  # a float32 template accepts float16
    load_arrays(dst, msg.tensors["agent"])
    for (k, a), b in zip(src.state_dict().items(), dst.state_dict().values()):
        assert a.dtype == b.dtype, k
        if a.is_floating_point():  # float16 keeps 11 significant bits: relative error <= 2**-11
            assert torch.allclose(a, b, rtol=2 ** -11, atol=6e-8), k
        else:
            assert torch.equal(a, b), k
    with pytest.raises(ConfigError):
        module_arrays(src, "bfloat16")


def test_decoded_weights_are_read_only_views_never_written():
    src, dst = net(), net()
    payload = bytearray(encode(Weights(run_id="r", version=2, tensors={"agent": module_arrays(src)})))
    before = bytes(payload)
    msg = decode(payload, Weights, template={"agent": template(src)})
    arr = msg.tensors["agent"]["0.weight"]
    assert not arr.flags.writeable and not arr.flags.owndata  # a view into the payload, not a copy
    with pytest.raises(ValueError):
        arr[0, 0] = 1.0
    load_arrays(dst, msg.tensors["agent"])
    assert bytes(payload) == before
    for a, b in zip(src.state_dict().values(), dst.state_dict().values()):
        assert torch.equal(a, b)



@pytest.mark.integration
@pytest.mark.timeout(60)
def test_weights_over_shared_memory_and_the_fallback_to_the_link():
    """Large weights go through the SHM pool to a same-host subscriber; one whose session has SHM off (as a
    remote peer) gets the same bytes over the link; a publisher without a usable pool sends plain bytes."""
    import threading

    import zenoh

    from saavn_common.bus.channels import WEIGHTS, RunBus
    from saavn_common.bus.session import BusConfig, free_port, open_session
    from saavn_common.bus.shm import ShmStager

    ep = f"tcp/127.0.0.1:{free_port()}"
    sessions = [open_session(BusConfig(mode="router", listen=[ep]))]
    try:
        pub = open_session(BusConfig(role="learner", connect=[ep]))
        subs = {shm: open_session(BusConfig(role="sim_worker", connect=[ep], shared_memory=shm))
                for shm in (True, False)}
        sessions += [pub, *subs.values()]
        got: dict[bool, list[tuple[bytes, bool]]] = {True: [], False: []}
        done = threading.Event()

        def on(shm: bool):
            def cb(sample: zenoh.Sample) -> None:
                got[shm].append((sample.payload.to_bytes(), sample.payload.as_shm() is not None))
                if all(len(v) == 2 for v in got.values()):
                    done.set()
            return cb
        for shm, s in subs.items():
            s.declare_subscriber(WEIGHTS.key_for("r"), on(shm))
        bus = RunBus(pub, "r")
        time.sleep(1.0)
        rng = np.random.default_rng(0)
        big = {"agent": {"w": rng.standard_normal(1 << 20).astype(np.float32)}}  # 4 MB: staged
        data = bus.publish_weights(Weights(run_id="r", version=1, tensors=big))
        staged = bus.__dict__["_weights_shm"]  # its pool must outlive the put, which returns before delivery
        bus.__dict__["_weights_shm"] = ShmStager(enabled=False)  # as where /dev/shm has no room
        data2 = bus.publish_weights(Weights(run_id="r", version=2, tensors=big))
        assert done.wait(20) and staged.reason_off is None
        assert [p for p, _ in got[True]] == [data, data2] == [p for p, _ in got[False]]
        assert [s for _, s in got[True]] == [True, False]  # SHM where both sides have it, then plain bytes
        assert not any(s for _, s in got[False])
        w = decode(got[False][0][0], Weights)
        assert np.array_equal(w.tensors["agent"]["w"], big["agent"]["w"])
    finally:
        for s in reversed(sessions):
            s.close()
