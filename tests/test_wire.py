"""The bus wire format: round trips, every rejection reason, and random bytes only ever raise WireError."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from saavn_common.bus import wire
from saavn_common.bus.wire import (ChunkSpec, Control, EvalResult, Heartbeat, TrajectoryChunk, Weights, WireError,
                                   decode, encode)

OBS_SPEC = {"depth": ((8, 8, 1), np.float32), "spectrogram": ((65, 26, 2), np.float32)}
HEADS = {"pos": 4, "vol": 11, "cat": 5}


def make_spec(T: int = 6, **kw) -> ChunkSpec:
    return ChunkSpec(obs=OBS_SPEC, T=T, hidden_size=16, num_attackers=1, head_sizes=tuple(HEADS.values()), **kw)


def make_chunk(spec: ChunkSpec, B: int = 3, seed: int = 0, run_id: str = "run1") -> TrajectoryChunk:
    obs, arrays = spec.example(B, seed)
    return TrajectoryChunk(run_id=run_id, worker_id="w-0", seq=7, policy_version=3, obs=obs, arrays=arrays,
                           episodes=[{"env": 1, "spl": 0.5, "success": True, "scene": "s0"}])


def assert_chunks_equal(a: TrajectoryChunk, b: TrajectoryChunk) -> None:
    for group in ("obs", "arrays"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert ga.keys() == gb.keys()
        for k in ga:
            assert ga[k].dtype == gb[k].dtype and np.array_equal(ga[k], gb[k]), (group, k)
    assert (a.run_id, a.worker_id, a.seq, a.policy_version, a.episodes) == (
        b.run_id, b.worker_id, b.seq, b.policy_version, b.episodes)


def test_chunk_round_trip_against_spec():
    spec = make_spec()
    chunk = make_chunk(spec)
    data = encode(chunk)
    assert data.find(b"pickle") == -1 and isinstance(data, bytes)
    back = decode(data, TrajectoryChunk, spec=spec, run_id="run1")
    assert_chunks_equal(chunk, back)
    assert back.T == spec.T and back.B == 3 and back.steps == 3 * spec.T
    # decode is a view over the received bytes, not a copy per array
    assert not back.obs["depth"].flags.writeable
    # generic decode (no expected type) returns the right class
    assert isinstance(decode(data), TrajectoryChunk)
    assert spec.nbytes(3) <= len(data) < spec.nbytes(3) + 4096


def test_agent_only_chunk_and_zenoh_like_payload():
    spec = ChunkSpec(obs=OBS_SPEC, T=4, hidden_size=16)  # no attacker: the agent arrays only
    chunk = make_chunk(spec)
    assert "attacker_action" not in chunk.arrays

    class FakeZBytes:  # anything with to_bytes() is accepted, like zenoh.ZBytes
        def __init__(self, b: bytes) -> None:
            self.b = b

        def to_bytes(self) -> bytes:
            return self.b

    back = decode(FakeZBytes(encode(chunk)), TrajectoryChunk, spec=spec)
    assert_chunks_equal(chunk, back)
    assert _reason(encode(make_chunk(make_spec(T=4))), spec=spec) == "bad_field"  # attacker arrays it has no use for


def test_other_messages_round_trip():
    w = Weights(run_id="r", version=12, tensors={"agent": {"fc.weight": np.ones((3, 4), np.float32),
                                                           "steps": np.array(5, np.int64)},
                                                 "attacker": {"fc.bias": np.zeros(4, np.float16)}},
                steps=300, update=4)
    wb = decode(encode(w), Weights, template={"agent": {"fc.weight": ((3, 4), "float32"), "steps": ((), "int64")},
                                              "attacker": {"fc.bias": ((4,), "float16")}})
    assert (wb.version, wb.steps, wb.update) == (12, 300, 4)
    assert np.array_equal(wb.tensors["agent"]["fc.weight"], w.tensors["agent"]["fc.weight"])
    assert wb.tensors["agent"]["steps"].shape == () and wb.nbytes() == w.nbytes()

    hb = Heartbeat(run_id="r", role="sim_worker", id="w-1", seq=3, status="waiting_weights", policy_version=-1,
                   pid=42, host="h", metrics_port=9102, steps=10, epoch=3,
                   counters={"chunks": 2, "steps_per_s": np.float32(1.5)})
    hb2 = decode(encode(hb), Heartbeat)
    assert (hb2.role, hb2.id, hb2.status, hb2.steps, hb2.epoch, hb2.done, hb2.counters["steps_per_s"]) == (
        "sim_worker", "w-1", "waiting_weights", 10, 3, False, 1.5)

    ev = EvalResult(run_id="r", policy_version=5, split="val_telephone", env="P_random", episodes=20,
                    metrics={"spl": 0.3, "success": 0.4, "r_mean": 2.5}, variant="saavn:PVC")
    ev2 = decode(encode(ev), EvalResult)
    assert (ev2.env, ev2.episodes, ev2.metrics) == ("P_random", 20, ev.metrics)

    ctl = Control(run_id="r", command="eval", target="evaluator", split="test_telephone", episodes=5, seq=1)
    ctl2 = decode(encode(ctl), Control, run_id="r")
    assert (ctl2.command, ctl2.target, ctl2.split, ctl2.envs, ctl2.episodes) == (
        "eval", "evaluator", "test_telephone", "", 5)
    assert ctl2.addressed_to("evaluator", "ev-1") and not ctl2.addressed_to("learner", "l")


def _reason(data: bytes, **kw) -> str:
    with pytest.raises(WireError) as ei:
        decode(data, **kw)
    return ei.value.reason


def _tamper(chunk: TrajectoryChunk, fn) -> bytes:
    obj = msgpack.unpackb(encode(chunk), raw=False)
    fn(obj)
    return msgpack.packb(obj, use_bin_type=True)


def test_every_rejection_reason():
    spec = make_spec()
    chunk = make_chunk(spec)
    good = encode(chunk)
    seen = set()

    def check(reason: str, data: bytes, **kw) -> None:
        kw.setdefault("spec", spec)
        assert _reason(data, **kw) == reason
        seen.add(reason)

    small = make_spec(T=spec.T, max_envs=1, max_episodes=1)
    check("too_large", encode(make_chunk(spec, B=40)), spec=small)
    check("too_large", encode(Heartbeat(run_id="r", role="learner", id="l", seq=0)) + b"\0" * (70 << 10),
          expect=Heartbeat)
    check("malformed", good[: len(good) // 2])
    check("malformed", b"\xc1garbage")
    check("malformed", msgpack.packb([1, 2, 3]))
    check("schema_version", _tamper(chunk, lambda o: o.__setitem__("v", 99)))
    check("wrong_type", _tamper(chunk, lambda o: o.__setitem__("type", "nope")))
    check("wrong_type", good, expect=Weights, spec=None)
    check("missing_field", _tamper(chunk, lambda o: o.pop("arrays")))
    check("missing_field", _tamper(chunk, lambda o: o["arrays"].pop("agent_logp")))
    check("missing_field", _tamper(chunk, lambda o: o["obs"].pop("depth")))
    check("bad_field", _tamper(chunk, lambda o: o.__setitem__("surprise", 1)))
    check("bad_field", _tamper(chunk, lambda o: o.__setitem__("worker_id", "a/*")))
    check("bad_field", _tamper(chunk, lambda o: o.__setitem__("seq", "7")))
    check("dtype", _tamper(chunk, lambda o: o["arrays"]["rewards"].__setitem__("dtype", "object")))
    bad = make_chunk(spec)
    bad.arrays["rewards"] = bad.arrays["rewards"].astype(np.float64)
    check("dtype", encode(bad))
    check("shape", encode(make_chunk(make_spec(T=5))))
    bad = make_chunk(spec)
    bad.obs["depth"] = bad.obs["depth"][:, :, :4]
    check("shape", encode(bad))
    check("size_mismatch", _tamper(chunk, lambda o: o["arrays"]["rewards"].__setitem__(
        "data", o["arrays"]["rewards"]["data"][:-4])))
    check("run_id", good, run_id="other")
    bad = make_chunk(spec)
    bad.arrays["attacker_action"][0, 0, 0, 1] = 11  # vol has 11 choices
    check("value_range", encode(bad))
    bad = make_chunk(spec)
    bad.arrays["attacker_prev_action"][0, 0, 0, 2] = -2  # -1 is "no previous action", -2 is nothing
    check("value_range", encode(bad))
    bad = make_chunk(spec)
    bad.arrays["agent_logp"][1, 1] = 0.5
    check("value_range", encode(bad))
    bad = make_chunk(spec)
    bad.arrays["masks"][0, 0] = 0.5
    check("value_range", encode(bad))
    bad = make_chunk(spec)
    bad.arrays["rewards"][0, 0] = 1e9  # a forged reward beyond what the run's reward definition allows
    check("value_range", encode(bad), spec=make_spec(reward_bound=20.0))
    assert decode(encode(bad), spec=spec).arrays["rewards"][0, 0] == 1e9  # unchecked without a bound
    check("value_range", _tamper(chunk, lambda o: o.__setitem__("policy_version", -3)))
    bad = make_chunk(spec)
    bad.arrays["rewards"][2, 0] = np.nan
    check("non_finite", encode(bad))
    assert seen == set(wire.REASONS)


def test_encode_refuses_unlisted_dtypes():
    with pytest.raises(WireError) as ei:
        wire.encode_array(np.array(["a"]), "x")
    assert ei.value.reason == "dtype"
    # big-endian arrays are converted, not refused
    be = np.arange(4, dtype=">f4")
    assert np.array_equal(wire.decode_array(msgpack.unpackb(msgpack.packb(wire.encode_array(be))), "x"), be)


def test_random_bytes_only_raise_wire_error():
    spec = make_spec()
    good = encode(make_chunk(spec, B=1))
    rnd = random.Random(0)
    samples = [bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 200))) for _ in range(300)]
    for _ in range(300):  # bit flips and truncations of a valid message hit the deeper validation paths
        b = bytearray(good)
        for _ in range(rnd.randint(1, 8)):
            b[rnd.randrange(len(b))] = rnd.getrandbits(8)
        samples.append(bytes(b[: rnd.randint(1, len(b))] if rnd.random() < 0.3 else b))
    for obj in ({"v": 1, "type": "chunk"}, {"v": 1, "type": "weights", "tensors": {"a": {"x": 1}}},
                {"v": 1, "type": "heartbeat", **{k: None for k in ("run_id", "role", "id")}}, {1: 2}, None, 3.5):
        samples.append(msgpack.packb(obj))
    accepted = 0
    for s in samples:
        for kw in ({"spec": spec}, {}):
            try:
                decode(s, **kw)
                accepted += 1
            except WireError as exc:
                assert exc.reason in wire.REASONS
    assert accepted < len(samples)  # the corpus did exercise the rejection paths


def test_weights_carry_the_learner_epoch_and_order_by_epoch_then_version():
    from saavn_common.bus import wire

    w = wire.Weights(run_id="r", version=3, epoch=7, tensors={"agent": {"w": np.ones(2, np.float32)}})
    back = wire.decode(w.encode(), wire.Weights, run_id="r")
    assert (back.epoch, back.version) == (7, 3)
    assert back.newer(6, 80)          # a resumed learner's lower version of a newer epoch replaces v80
    assert back.newer(7, 2) and not back.newer(7, 3) and not back.newer(8, 0)


def _plain_bins(x):
    if isinstance(x, dict):
        return {k: _plain_bins(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_plain_bins(v) for v in x]
    return bytes(x) if isinstance(x, memoryview) else x


def test_zerocopy_packing_is_msgpacks_and_reads_back_as_views():
    from saavn_common.bus import zerocopy

    big = np.arange(50_000, dtype=np.float32)
    objs = [None, True, False, 0, 127, 128, 65536, 2 ** 64 - 1, -1, -33, -2 ** 63, 1.5, float("inf"), "", "é" * 40,
            "x" * 300, "y" * 70_000, b"", b"z" * 300, b"q" * 70_000, list(range(20)), [[[]]], {"a": {"b": [1, 2]}},
            {f"k{i}": i for i in range(70_000)}, {"arr": {"data": memoryview(big).cast("B"), "shape": [50_000]}},
            make_chunk(make_spec()).to_wire()]
    for obj in objs:
        packed = msgpack.packb(obj, use_bin_type=True)
        assert zerocopy.packb(obj) == packed, type(obj)
        assert _plain_bins(zerocopy.unpack_views(packed)) == msgpack.unpackb(packed, raw=False), repr(obj)[:40]
    view = zerocopy.unpack_views(zerocopy.packb({"d": memoryview(big).cast("B")}))["d"]
    assert isinstance(view, memoryview) and view.readonly
    for bad in (b"", b"\xc1", b"\x92\x01", b"\x01\x02", b"\xd4\x01\x02", b"\x81\x01\x02", b"\xa2\xff\xfe",
                b"\xdd\xff\xff\xff\xff", b"\x91" * 40 + b"\xc0", b"\xc6\x00\x00\x10\x00ab"):
        with pytest.raises(WireError) as ei:
            zerocopy.unpack_views(bad)
        assert ei.value.reason == "malformed", bad


def test_weights_decode_rejects_random_bytes_and_non_finite_values():
    w = Weights(run_id="r", version=1, tensors={"agent": {"w": np.ones(3000, np.float16)}})
    good = encode(w)
    rnd = random.Random(1)
    for _ in range(300):
        b = bytearray(good)
        for _ in range(rnd.randint(1, 8)):
            b[rnd.randrange(len(b))] = rnd.getrandbits(8)
        try:
            decode(bytes(b[: rnd.randint(1, len(b))] if rnd.random() < 0.3 else b), Weights)
        except WireError as exc:
            assert exc.reason in wire.REASONS
    for dtype in (np.float16, np.float32, np.float64):
        for value in (np.inf, -np.inf, np.nan):
            bad = Weights(run_id="r", version=1, tensors={"agent": {"w": np.ones(3000, dtype)}})
            bad.tensors["agent"]["w"][5] = value
            with pytest.raises(WireError) as ei:
                decode(encode(bad), Weights)
            assert ei.value.reason == "non_finite"
    w.tensors["agent"]["w"][5] = 65504.0  # float16's largest finite value is fine
    assert decode(encode(w), Weights).tensors["agent"]["w"][5] == 65504.0
