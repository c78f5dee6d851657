"""Weight broadcast latency, the shipped path beside the paths it replaced, interleaved in one run (bench/bus.py (3)).

The publisher holds the paper-size nets (AgentNet + AttackerPolicy, hidden 512) and does what the learner's
``_publish`` does; S subscriber processes (torch.set_num_threads(1), as a sim worker) take the payload out of the
zenoh sample, decode + validate it against the nets' template and load it into their own copies of the nets, as
``_swap_weights`` does. Modes, each lever on top of the previous one, round-robin per broadcast so that load
drifting on a shared machine hits all alike:

* ``baseline``: the code as of c81bfe3: ``msgpack.packb`` encode, a plain bytes put (the 31.8 MB message misses
  zenoh's 16 MiB implicit SHM pool, so it goes over loopback TCP via the router to every subscriber),
  ``msgpack.unpackb`` (a copy of every array), ``np.isfinite`` masks, ``.to(dtype)`` before ``copy_``;
* ``shm``: baseline, but the put staged in the weights SHM pool (channels.publish_weights + shm.py);
* ``views``: the shipped default: + one-copy packing, arrays decoded as views into the payload, min/max finite
  checks, one ``copy_`` per parameter;
* ``float16``: + ``dist.weights_dtype=float16`` (half the bytes; widened inside the same ``copy_``).

Latency = last subscriber's time minus the publisher's time before ``module_arrays`` (same host clock): "loaded"
is what a worker waits for; "decoded" (from the put) is the figure this bench printed before.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
import warnings
from typing import Callable

import msgpack
import numpy as np
import torch

from saavn_common.bus import codec, wire
from saavn_common.bus.channels import WEIGHTS, RunBus
from saavn_common.bus.wire import Expect, Weights

MODES = ("baseline", "shm", "views", "float16")
OLD = frozenset(("baseline", "shm"))  # modes that run the old encode / decode / load code


def nets(obs: dict, heads: dict) -> dict[str, torch.nn.Module]:
    from saavn_common.rl.config import ModelConfig
    from saavn_common.rl.networks import AgentNet, AttackerPolicy
    torch.manual_seed(0)
    cfg = ModelConfig()
    return {"agent": AgentNet(obs, cfg), "attacker": AttackerPolicy(obs, cfg, heads, num_attackers=1)}


# --------------------------------------------------------------------------------------------- the old path

def old_encode(msg: Weights) -> bytes:
    body = msg.to_wire()
    body.update(v=wire.SCHEMA_VERSION, type=msg.TYPE)
    return msgpack.packb(body, use_bin_type=True)


def _old_finite(arr: np.ndarray, where: str) -> None:
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        raise codec.WireError("non_finite", f"{where}: contains NaN or inf")


def old_decode(data: bytes, template: dict) -> Weights:
    obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    for k in ("v", "type"):
        obj.pop(k)
    wire.finite = _old_finite  # Weights.from_wire's check as it was
    try:
        return Weights.from_wire(obj, Expect(template=template))
    finally:
        wire.finite = codec.finite


def old_load(module: torch.nn.Module, arrays: dict) -> None:
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        for name, dst in module.state_dict().items():
            dst.copy_(torch.as_tensor(np.asarray(arrays[name])).to(dst.dtype))


# --------------------------------------------------------------------------------------------- processes

def subscriber(session, obs: dict, heads: dict) -> None:
    """Child process: load every broadcast into its nets in the mode the parent names on stdin."""
    from saavn_common.rl.networks import load_arrays, template
    torch.set_num_threads(1)
    mine = nets(obs, heads)
    tmpl = {k: template(m) for k, m in mine.items()}
    mode = ["views"]

    def on_sample(sample) -> None:
        t0 = time.time()
        data = sample.payload.to_bytes()
        t1 = time.time()
        w = old_decode(data, tmpl) if mode[0] in OLD else wire.decode(data, Weights, template=tmpl)
        t2 = time.time()
        for k, m in mine.items():
            (old_load if mode[0] in OLD else load_arrays)(m, w.tensors[k])
        print("RECV " + json.dumps([w.version, t0, t1, t2, time.time()]), flush=True)

    session.declare_subscriber(WEIGHTS.key_for("bench"), on_sample)
    print("READY", flush=True)
    for line in sys.stdin:  # "MODE <name>" before each broadcast; EOF: stop
        mode[0] = line.split()[1]
        print("OK", flush=True)


def _publish(bus: RunBus, mine: dict, mode: str, version: int) -> tuple[float, list[float]]:
    """One broadcast; returns (t0, [encode, stage+put] seconds)."""
    from saavn_common.rl.networks import module_arrays
    t0 = time.time()
    dtype = "float16" if mode == "float16" else "float32"
    msg = Weights(run_id="bench", version=version, tensors={k: module_arrays(m, dtype) for k, m in mine.items()})
    data = old_encode(msg) if mode in OLD else wire.encode(msg)
    t1 = time.time()
    bus.publish_weights(data, shm=mode != "baseline")
    return t0, [t1 - t0, time.time() - t1, len(data)]


def bench_broadcast(session, spawn: Callable[[], subprocess.Popen], n_sub: int, reps: int, obs: dict, heads: dict,
                    label: str) -> dict[str, float]:
    """Print per-mode medians; return mode -> median publish -> all loaded (s)."""
    mine = nets(obs, heads)
    bus = RunBus(session, "bench")
    subs = [spawn() for _ in range(n_sub)]
    for s in subs:
        assert s.stdout.readline().strip() == "READY"
    time.sleep(1.0)
    rows: dict[str, list[list[float]]] = {m: [] for m in MODES}
    for v in range(reps + 1):
        for mode in MODES:
            for s in subs:
                s.stdin.write(f"MODE {mode}\n")
                s.stdin.flush()
            for s in subs:
                assert s.stdout.readline().strip() == "OK"
            t0, pub = _publish(bus, mine, mode, v * len(MODES) + MODES.index(mode))
            t_put = t0 + pub[0]
            rec = [json.loads(s.stdout.readline().split(" ", 1)[1]) for s in subs]
            if v:  # the first round pays connection and SHM warm-up
                rows[mode].append([*pub, max(r[1] for r in rec) - t0, max(r[3] for r in rec) - t_put,
                                   max(r[4] for r in rec) - t0, *(statistics.median(r[i + 1] - r[i] for r in rec)
                                                                   for i in (1, 2, 3))])
            time.sleep(0.3)
    for s in subs:
        s.stdin.close()
        s.wait(20)
    bus.close()
    return _report(rows, n_sub, label)


def _report(rows: dict[str, list[list[float]]], n_sub: int, label: str) -> dict[str, float]:
    print(f"(3) broadcast [{label}] to {n_sub} subscribers (paper-size nets), medians of {len(rows[MODES[0]])} per "
          f"mode, interleaved; ms from the publisher's module_arrays unless noted:")
    print("    mode       MB  | encode  put(+SHM) | all arrived  put->all decoded  ALL LOADED | per subscriber: "
          "to_bytes decode load")
    out = {}
    for mode, rs in rows.items():
        m = [statistics.median(col) for col in zip(*rs)]
        out[mode] = m[5]
        print(f"    {mode:9s} {m[2] / 1e6:4.1f} | {m[0] * 1e3:6.1f} {m[1] * 1e3:8.1f}   | {m[3] * 1e3:9.1f} "
              f"{m[4] * 1e3:14.1f} {m[5] * 1e3:13.1f} | {m[6] * 1e3:20.1f} {m[7] * 1e3:6.1f} {m[8] * 1e3:5.1f}")
    base = out["baseline"]
    print("    all loaded vs baseline (same run): " + ", ".join(f"{k} {v / base:.2f}x" for k, v in out.items()
                                                               if k != "baseline") + " (target <= 100 ms)")
    return out
