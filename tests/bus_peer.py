"""A bus client process for multi-host tests (run inside a network namespace or on loopback).

    python tests/bus_peer.py serve  ENDPOINT RUN_ID N      # serve weights/latest v7, exit after chunk seq N-1
    python tests/bus_peer.py work   ENDPOINT RUN_ID ID N   # fetch weights (late joiner), publish N chunks

Shared memory is off (SAAVN_TEST_SHM=1 turns it on): namespaces share /dev/shm, and the point is the link.

Prints one line per event (READY, WEIGHTS <version>, CHUNK <worker> <seq> <policy version>, DONE <seqs seen>) for
the test to read.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from saavn_common.bus.channels import RunBus  # noqa: E402
from saavn_common.bus.keys import last_chunk  # noqa: E402
from saavn_common.bus.session import BusConfig, close_session, open_session  # noqa: E402
from saavn_common.bus.wire import TrajectoryChunk, Weights, decode  # noqa: E402
from test_wire import make_chunk, make_spec  # noqa: E402


SHM = os.environ.get("SAAVN_TEST_SHM") == "1"


def out(*parts) -> None:
    print(*parts, flush=True)


def serve(endpoint: str, run_id: str, n: int) -> int:
    session = open_session(BusConfig(connect=[endpoint], connect_timeout_s=10, shared_memory=SHM))
    bus = RunBus(session, run_id)
    spec = make_spec()
    bus.publish_weights(Weights(run_id=run_id, version=7, tensors={"agent": {"w": np.ones(1000, np.float32)}}))
    bus.serve_latest_weights()
    seen: set = set()
    done = threading.Event()

    def on_chunk(key: str, payload: bytes) -> None:
        c = decode(payload, TrajectoryChunk, spec=spec, run_id=run_id)
        if (c.worker_id, c.seq) not in seen:
            seen.add((c.worker_id, c.seq))
            out("CHUNK", last_chunk(key), c.seq, c.policy_version)
        if c.seq >= n - 1:  # the last one: a chunk lost before it must not keep the peer waiting (the test says)
            done.set()

    bus.subscribe_chunks(on_chunk)
    out("READY")
    ok = done.wait(60)
    out("DONE" if ok else "TIMEOUT", ",".join(str(q) for _, q in sorted(seen)))
    close_session(session, bus, timeout_s=5)
    return 0 if ok else 1


def work(endpoint: str, run_id: str, worker_id: str, n: int) -> int:
    session = open_session(BusConfig(connect=[endpoint], connect_timeout_s=10, shared_memory=SHM))
    bus = RunBus(session, run_id)
    data, end = None, time.monotonic() + 30
    while data is None and time.monotonic() < end:
        data = bus.fetch_latest_weights(timeout_s=1.0)
    if data is None:
        out("NO_WEIGHTS")
        return 1
    version = decode(data, Weights, run_id=run_id).version
    out("WEIGHTS", version)
    pub, spec = bus.chunk_publisher(worker_id), make_spec()
    for seq in range(n):
        chunk = make_chunk(spec, seed=seq, run_id=run_id)
        chunk.worker_id, chunk.seq, chunk.policy_version = worker_id, seq, version
        pub.put(chunk)
        time.sleep(0.05)
    time.sleep(1.0)  # let the last puts drain before the session closes
    out("DONE")
    close_session(session, bus, timeout_s=5)
    return 0


if __name__ == "__main__":
    mode, args = sys.argv[1], sys.argv[2:]
    rc = serve(args[0], args[1], int(args[2])) if mode == "serve" else work(args[0], args[1], args[2], int(args[3]))
    sys.stdout.flush()
    os._exit(rc)  # not sys.exit: interpreter teardown must not wait on a zenoh runtime that close left behind
