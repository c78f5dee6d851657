"""A real router process and two client sessions on loopback exchange a chunk, weights and a queryable reply."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from saavn_common.bus import keys
from saavn_common.bus.channels import CHUNKS, RunBus
from saavn_common.bus.session import BusConfig, check_endpoint, free_port, open_session
from saavn_common.bus.wire import Heartbeat, TrajectoryChunk, Weights, decode
from saavn_common.errors import ConfigError

from test_wire import assert_chunks_equal, make_chunk, make_spec

ROOT = Path(__file__).resolve().parents[1]


def start_router(port: int, host: str = "127.0.0.1", prefix: list[str] | None = None) -> subprocess.Popen:
    cmd = [*(prefix or []), sys.executable, "-m", "saavn_common.bus.router", "--listen", f"tcp/{host}:{port}"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def open_client(port: int, host: str = "127.0.0.1", deadline_s: float = 10.0):
    """Connect, retrying while the router process is still starting."""
    end = time.monotonic() + deadline_s
    while True:
        try:
            return open_session(BusConfig(connect=[f"tcp/{host}:{port}"], connect_timeout_s=1.0))
        except ConfigError:
            if time.monotonic() > end:
                raise


def wait_for(pred, timeout_s: float = 10.0, step_s: float = 0.02) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_router_relays_chunks_weights_and_queries():
    port = free_port()
    router = start_router(port)
    a = b = None
    try:
        a, b = open_client(port), open_client(port)
        bus_a, bus_b = RunBus(a, "run1"), RunBus(b, "run1")
        spec = make_spec()
        got: list[tuple[str, bytes]] = []
        arrived = threading.Event()

        def on_chunk(key: str, payload: bytes) -> None:
            got.append((key, payload))
            arrived.set()

        bus_b.subscribe_chunks(on_chunk)
        learner_weights = Weights(run_id="run1", version=4, tensors={"agent": {"w": np.arange(6, dtype=np.float32)}})
        bus_b.publish_weights(learner_weights)  # before anyone listens: only the queryable can deliver it
        bus_b.serve_latest_weights()
        hbs: list[bytes] = []
        bus_b.subscribe_heartbeats(lambda k, p: hbs.append(p))

        # late joiner: the queryable answers through the router
        data = None
        end = time.monotonic() + 10
        while data is None and time.monotonic() < end:
            data = bus_a.fetch_latest_weights(timeout_s=1.0)
        assert data is not None, "no reply from the weights/latest queryable"
        w = decode(data, Weights, run_id="run1")
        assert w.version == 4 and np.array_equal(w.tensors["agent"]["w"], np.arange(6))

        chunk = make_chunk(spec)
        pub = bus_a.chunk_publisher("w-0")
        # subscriptions propagate asynchronously through the router: resend until the first one lands
        end = time.monotonic() + 10
        while not arrived.is_set() and time.monotonic() < end:
            pub.put(chunk)
            arrived.wait(0.2)
        assert got, "chunk never reached the subscriber"
        key, payload = got[0]
        assert key == CHUNKS.key_for("run1", worker_id="w-0") and keys.last_chunk(key) == "w-0"
        assert_chunks_equal(chunk, decode(payload, TrajectoryChunk, spec=spec, run_id="run1"))

        assert wait_for(lambda: (bus_a.heartbeat(Heartbeat(run_id="run1", role="sim_worker", id="w-0", seq=0))
                                 or bool(hbs)), 10, 0.2)
        assert decode(hbs[0], Heartbeat).id == "w-0"
        # other runs on the same router are invisible
        other = RunBus(a, "run2")
        other.chunk_publisher("w-9").put(make_chunk(spec, run_id="run2"))
        time.sleep(0.3)
        assert all(keys.last_chunk(k) == "w-0" for k, _ in got)
        bus_a.close()
        bus_b.close()
    finally:
        for s in (a, b):
            if s is not None:
                s.close()
        router.terminate()
        out, _ = router.communicate(timeout=10)
    assert router.returncode == 0, out
    assert "listening on" in out


def test_client_without_router_fails_with_one_line():
    port = free_port()
    with pytest.raises(ConfigError, match="cannot open zenoh client session"):
        open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=0.3))


@pytest.mark.parametrize("bad", ["127.0.0.1:7447", "tcp/host", "tcp/host:99999", "http://x:1", ""])
def test_bad_endpoints_are_config_errors(bad):
    with pytest.raises(ConfigError):
        check_endpoint(bad)


def test_good_endpoints_and_default_connect():
    assert check_endpoint("tcp/0.0.0.0:7447") == "tcp/0.0.0.0:7447"
    assert check_endpoint("tcp/[::1]:7447") == "tcp/[::1]:7447"
    assert check_endpoint("udp/example.org:7447") == "udp/example.org:7447"
    assert BusConfig().connect == ["tcp/127.0.0.1:7447"]
    assert BusConfig(mode="router", listen=["tcp/0.0.0.0:1"]).to_zenoh().get_json("scouting/multicast/enabled") == "false"
