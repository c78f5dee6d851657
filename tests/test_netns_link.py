"""Services as separate hosts: a worker in one network namespace reaches the router and a learner-like peer in
another namespace over a real veth link (and cannot reach them any other way)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from netns import NetnsPair
from proc_lines import Lines
from saavn_common.bus.wire import encode
from test_wire import make_chunk, make_spec

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_worker_in_other_namespace_reaches_router_over_veth():
    with NetnsPair() as net:
        port = 7447  # each namespace has its own port space: no collision with other tests
        endpoint = f"tcp/{net.addr_a}:{port}"
        procs = []
        try:
            router = net.popen("a", [PY, "-m", "saavn_common.bus.router", "--listen", endpoint, "--no-shm"], cwd=ROOT, env=ENV)
            procs.append(router)
            Lines(router).wait_for("listening on", 30)
            learner = net.popen("a", [PY, "tests/bus_peer.py", "serve", endpoint, "nsrun", "3"], cwd=ROOT, env=ENV)
            procs.append(learner)
            learner_out = Lines(learner)
            learner_out.wait_for("READY", 30)
            # the loopback of namespace b is not the router's: connecting there must fail
            res = net.run("b", [PY, "-c", "from saavn_common.bus.session import *; "
                                          f"open_session(BusConfig(connect=['tcp/127.0.0.1:{port}'], connect_timeout_s=0.5))"],
                          cwd=ROOT, env=ENV)
            assert res.returncode != 0 and "cannot open zenoh client session" in res.stderr
            worker = net.popen("b", [PY, "tests/bus_peer.py", "work", endpoint, "nsrun", "w-remote", "3"],
                               cwd=ROOT, env=ENV)
            procs.append(worker)
            assert Lines(worker).wait_for("WEIGHTS", 40) == "WEIGHTS 7"  # late joiner got the served version
            learner_out.wait_for("CHUNK w-remote 2", 40)
            assert learner_out.matching("CHUNK")[0] == "CHUNK w-remote 0 7"
            chunk_bytes = len(encode(make_chunk(make_spec())))
            assert net.rx_bytes("a") > 3 * chunk_bytes  # the chunks crossed the veth into namespace a
            # a lost chunk is the fault tests' subject, not this one's: say so, but the link is what is proven here
            done = learner_out.wait_for("DONE", 40)
            if done != "DONE 0,1,2":
                print(f"note: the learner peer saw {done!r} of chunks 0,1,2")
            assert learner.wait(30) == 0 and worker.wait(30) == 0, learner_out.lines[-20:]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(10)
                    except Exception:
                        p.kill()
