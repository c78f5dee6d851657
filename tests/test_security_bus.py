"""The bus over mutual TLS with the router's access-control list, tried as a hostile client would: a real router
process on loopback (free port, multicast off), sessions of several identities against it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from proc_lines import Lines
from saavn_common.bus import keys
from saavn_common.bus.certs import make_certs
from saavn_common.bus.channels import HEARTBEATS, WEIGHTS_LATEST, RunBus
from saavn_common.bus.session import BusConfig, free_port, open_session
from saavn_common.bus.wire import Control, RunConfig, Weights, decode, encode
from saavn_common.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
RUN = "sec1"
CERTS = os.environ.get("SAAVN_CERTS")

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not CERTS, reason="suite runs insecure (SAAVN_TEST_INSECURE=1)")]


class RouterProc:
    """``python -m saavn_common.bus.router`` with the suite's certificates: mTLS and the ACL."""

    def __init__(self, *extra: str, env: dict | None = None) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "saavn_common.bus.router", "--listen", self.endpoint, *extra]
        env = dict(os.environ if env is None else env, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        self.out = Lines(self.proc)
        self.out.wait_for("listening on", 30)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture
def router():
    r = RouterProc()
    assert "mutual TLS, access control on" in r.out.wait_for("listening on", 1)
    yield r
    r.close()


def client(endpoint: str, role: str, certs: str | None = CERTS, timeout_s: float = 5.0) -> zenoh.Session:
    return open_session(BusConfig(connect=[endpoint], role=role, certs=certs, connect_timeout_s=timeout_s))


def wait_until(pred, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def raw_tls_client(endpoint: str, tls: dict) -> zenoh.Config:
    """A zenoh client config outside our helpers (what a rogue would write)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("connect/timeout_ms", "1500")
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


@pytest.mark.timeout(60)
def test_no_certificate_or_other_ca_cannot_open_a_session(router, tmp_path):
    tls_ep = router.endpoint.replace("tcp/", "tls/")
    # positive control: our own certificate gets in
    client(router.endpoint, "sim_worker").close()
    # plain TCP to the TLS port
    with pytest.raises(ConfigError, match="cannot open zenoh client session .*plain TCP"):
        open_session(BusConfig(connect=[router.endpoint], insecure=True, connect_timeout_s=1.5))
    # TLS that trusts the CA but presents no certificate (mTLS refuses)
    with pytest.raises(zenoh.ZError):
        zenoh.open(raw_tls_client(tls_ep, {"root_ca_certificate": f"{CERTS}/ca.crt"}))
    # a certificate with the right common name from another CA
    other = make_certs(tmp_path / "other")
    with pytest.raises(ConfigError, match="cannot open zenoh client session"):
        client(router.endpoint, "learner", certs=str(other), timeout_s=1.5)
    # the other CA's certificate even when trusting ours (the router checks the client chain)
    with pytest.raises(zenoh.ZError):
        zenoh.open(raw_tls_client(tls_ep, {"root_ca_certificate": f"{CERTS}/ca.crt", "enable_mtls": True,
                                           "connect_certificate": f"{other}/learner.crt",
                                           "connect_private_key": f"{other}/learner.key"}))
    assert router.proc.poll() is None


@pytest.mark.timeout(60)
def test_worker_cannot_put_weights_control_or_others_heartbeats(router):
    sessions = {r: client(router.endpoint, r) for r in ("learner", "sim_worker", "evaluator", "operator")}
    try:
        bus = {r: RunBus(s, RUN) for r, s in sessions.items()}
        seen: dict[str, list[tuple[str, bytes]]] = {"learner": [], "evaluator": []}
        for r in seen:
            bus[r].subscribe_control(lambda k, p, r=r: seen[r].append((k, p)))
            bus[r].subscribe_heartbeats(lambda k, p, r=r: seen[r].append((k, p)))
        bus["evaluator"].subscribe_weights(lambda k, p: seen["evaluator"].append((k, p)))
        time.sleep(0.5)  # subscriptions propagate through the router
        forged_w = Weights(run_id=RUN, version=10_000, tensors={"agent": {"w": np.full(4, 1000.0, np.float32)}})
        rogue = bus["sim_worker"]
        rogue.publish_weights(forged_w)
        rogue.send_control(Control(run_id=RUN, command="stop", target="all"))
        sessions["sim_worker"].put(HEARTBEATS.key_for(RUN, role="learner", id="learner-0"), b"forged learner heartbeat")
        sessions["sim_worker"].put(WEIGHTS_LATEST.key_for(RUN), encode(forged_w))
        # what the legitimate identities send does arrive (so "nothing seen" above means refused, not slow)
        real_w = Weights(run_id=RUN, version=1, tensors={"agent": {"w": np.zeros(4, np.float32)}})
        bus["learner"].publish_weights(real_w)
        bus["operator"].send_control(Control(run_id=RUN, command="eval", target="evaluator"))
        assert wait_until(lambda: len(seen["evaluator"]) >= 2 and len(seen["learner"]) >= 1)
        time.sleep(0.5)
        ev = [(keys.last_chunk(k), p) for k, p in seen["evaluator"]]
        assert sorted(k for k, _ in ev) == ["evaluator", "weights"], ev
        assert decode(dict(ev)["weights"], Weights, run_id=RUN).version == 1
        # the learner sees the operator's control only; nothing from the worker
        assert [decode(p, Control, run_id=RUN).command for _, p in seen["learner"]] == ["eval"]
        assert all(b"forged" not in p for r in seen for _, p in seen[r])
    finally:
        for s in sessions.values():
            s.close()


@pytest.mark.timeout(90)
def test_queryables_answer_only_authorised_roles_and_only_the_learner_serves(router):
    cfg = encode(RunConfig(run_id=RUN, config=json.dumps({"variant": "avn"})))
    w = encode(Weights(run_id=RUN, version=3, tensors={"agent": {"w": np.ones(2, np.float32)}}))
    # a worker serving a forged configuration first: nobody may reach it
    rogue = client(router.endpoint, "sim_worker")
    askers = {r: client(router.endpoint, r) for r in ("sim_worker", "evaluator", "operator", "router")}
    learner = None
    try:
        RunBus(rogue, RUN).serve_config(encode(RunConfig(run_id=RUN, config=json.dumps({"variant": "forged"}))))
        time.sleep(0.5)
        assert RunBus(askers["evaluator"], RUN).fetch_config(timeout_s=1.0) is None
        learner = client(router.endpoint, "learner")
        lb = RunBus(learner, RUN)
        lb.serve_config(cfg)
        lb.publish_weights(w)
        lb.serve_latest_weights()
        for role in ("sim_worker", "evaluator", "operator"):
            b = RunBus(askers[role], RUN)
            assert wait_until(lambda: b.fetch_config(timeout_s=1.0) == cfg, 10), role
            assert b.fetch_latest_weights(timeout_s=1.0) == w, role
        # an authenticated identity without a policy (the router's own certificate as a client) gets no answer
        b = RunBus(askers["router"], RUN)
        assert b.fetch_config(timeout_s=1.0) is None and b.fetch_latest_weights(timeout_s=1.0) is None
        # ... and neither may it subscribe to what others put
        got: list = []
        b.subscribe_weights(lambda k, p: got.append(p))
        time.sleep(0.3)
        lb.publish_weights(w)
        time.sleep(0.5)
        assert got == []
    finally:
        for s in [rogue, *askers.values(), *([learner] if learner else [])]:
            s.close()


@pytest.mark.timeout(60)
def test_acl_binds_chunk_keys_to_identities_only_statically(tmp_path):
    """What zenoh's ACL can express: a per-worker rule needs a certificate per worker and a rule naming its id,
    fixed when the router starts (no substitution of the peer's identity into the key)."""
    from saavn_common.bus.acl import POLICY, access_control
    d = make_certs(tmp_path / "fleet", extra_common_names=("w1", "w2"))
    policy = dict(POLICY)
    for wid in ("w1", "w2"):
        policy[wid] = {**POLICY["sim_worker"], "put": (f"chunks/{wid}", f"heartbeat/sim_worker/{wid}")}
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"

    def cfg(mode: str, cn: str) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([ep]))
        side = "listen" if mode == "router" else "connect"
        c.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(d / "ca.crt"), "enable_mtls": True,
            f"{side}_certificate": str(d / f"{cn}.crt"), f"{side}_private_key": str(d / f"{cn}.key")}))
        if mode == "router":
            c.insert_json5("access_control", json.dumps(access_control(policy)))
        return c

    router = zenoh.open(cfg("router", "router"))
    sessions = [zenoh.open(cfg("client", cn)) for cn in ("learner", "w1")]
    try:
        got: list[str] = []
        ready = threading.Event()
        RunBus(sessions[0], RUN).subscribe_chunks(lambda k, p: (got.append(keys.last_chunk(k)), ready.set()))
        w1 = RunBus(sessions[1], RUN)
        own, other = w1.chunk_publisher("w1"), w1.chunk_publisher("w2")
        end = time.monotonic() + 10
        while not ready.is_set() and time.monotonic() < end:
            other.put(b"posing as w2")
            own.put(b"own id")
            ready.wait(0.2)
        time.sleep(0.3)
        assert got and set(got) == {"w1"}, got
    finally:
        for s in sessions:
            s.close()
        router.close()


def _run(cmd: list[str], env: dict, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, env=dict(env, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.timeout(120)
def test_secure_by_default_refuses_without_certificates_and_insecure_warns_once(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("SAAVN_CERTS", "SAAVN_INSECURE")}
    port = free_port()
    # a router reachable from the network, without certificates: one line, exit 2, nothing listens
    r = _run([sys.executable, "-m", "saavn_common.bus.router", "--listen", f"tcp/0.0.0.0:{port}"], env)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "secure by default" in lines[0] and "saavn certs --out DIR" in lines[0], r.stderr
    assert "--insecure" in lines[0]
    # a service dialling a remote router, same
    w = _run([sys.executable, "-m", "services.sim_worker", "--connect", "tcp/192.0.2.1:7447", "--run-id", RUN,
              "--data-root", str(tmp_path)], env)
    assert w.returncode == 2 and "secure by default" in w.stderr, w.stderr
    assert "Traceback" not in w.stderr
    # --insecure: runs, one warning line
    p = subprocess.Popen([sys.executable, "-m", "saavn_common.bus.router", "--listen", f"tcp/0.0.0.0:{port}",
                          "--insecure"], cwd=ROOT, env=dict(env, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    out = Lines(p)
    try:
        assert "plain TCP" in out.wait_for("listening on", 30)
    finally:
        p.terminate()
        p.wait(10)
    warnings = [ln for ln in out.lines if "WARNING" in ln]
    assert len(warnings) == 1 and "--insecure" in warnings[0], out.lines
    # SAAVN_INSECURE=1 does the same for every process that inherits it; both variables set is an error
    both = _run([sys.executable, "-m", "saavn_common.bus.router", "--listen", f"tcp/0.0.0.0:{port}"],
                dict(env, SAAVN_INSECURE="1", SAAVN_CERTS=CERTS))
    assert both.returncode == 2 and "both SAAVN_CERTS and SAAVN_INSECURE" in both.stderr, both.stderr


def test_endpoints_under_mtls_and_flag_conflicts(tmp_path):
    cfg = BusConfig(connect=["tcp/10.0.0.1:7447", "tls/[::1]:7448"], certs=CERTS, role="sim_worker")
    assert cfg.secure and cfg.endpoints("connect") == ["tls/10.0.0.1:7447", "tls/[::1]:7448"]
    assert cfg.connect == ["tcp/10.0.0.1:7447", "tls/[::1]:7448"]  # what the user wrote stays as written
    with pytest.raises(ConfigError, match="cannot carry mutual TLS"):
        BusConfig(connect=["udp/10.0.0.1:7447"], certs=CERTS).to_zenoh()
    with pytest.raises(ConfigError, match="tls/ endpoint needs certificates"):
        BusConfig(connect=["tls/10.0.0.1:7447"], insecure=True).to_zenoh()
    with pytest.raises(ConfigError, match="exclude each other"):
        BusConfig(certs=CERTS, insecure=True)
    with pytest.raises(ConfigError, match="role"):
        BusConfig(role="admin")
    with pytest.raises(ConfigError, match=r"lacks .*learner\.crt.*saavn certs --out"):
        BusConfig(certs=str(tmp_path), role="learner").to_zenoh()
    assert BusConfig(insecure=True).secure is False  # an explicit --insecure beats the inherited SAAVN_CERTS
    assert BusConfig(mode="router").role == "router" and BusConfig().role == "operator"
    z = BusConfig(mode="router", listen=["tcp/0.0.0.0:1"], certs=CERTS).to_zenoh()
    acl = json.loads(z.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["enable_mtls"] and tls["listen_certificate"].endswith("router.crt")


@pytest.mark.timeout(90)
def test_the_learner_sees_a_killed_workers_token_withdrawn_at_once_and_no_forged_token(router, tmp_path):
    """Membership by zenoh liveliness under the ACL: a worker process's token reaches the learner's watch, its
    kill -9 withdraws it within seconds (the heartbeat timeout is 10 s), and the learner may watch the workers'
    tokens only (a watch of every role's is refused whole)."""
    learner = client(router.endpoint, "learner")
    events: list[tuple[str, bool, float]] = []
    try:
        RunBus(learner, RUN).watch_alive("sim_worker", lambda wid, up: events.append((wid, up, time.monotonic())))
        code = ("import sys, time; from saavn_common.bus.channels import RunBus; "
                "from saavn_common.bus.session import BusConfig, open_session; "
                f"s = open_session(BusConfig(connect=[{router.endpoint!r}], role='sim_worker', certs={CERTS!r})); "
                f"b = RunBus(s, {RUN!r}); b.declare_alive('sim_worker', 'w-live'); "
                "print('READY', flush=True); time.sleep(120)")
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out = Lines(proc)
        try:
            out.wait_for("READY", 30)
            assert wait_until(lambda: ("w-live", True) in [(w, u) for w, u, _ in events], 15), events
            watch_all = []
            ops = client(router.endpoint, "learner")
            try:  # the learner may watch only workers: a watch of every role is refused whole
                ops.liveliness().declare_subscriber(f"saavn/{RUN}/alive/**",
                                                                         lambda s: watch_all.append(str(s.key_expr)),
                                                                         history=True)
                time.sleep(1.0)
            finally:
                ops.close()
            assert watch_all == [], watch_all
            t_kill = time.monotonic()
            proc.kill()
            assert wait_until(lambda: ("w-live", False) in [(w, u) for w, u, _ in events], 15), events
            seen_after = next(t for w, u, t in events if w == "w-live" and not u) - t_kill
            print(f"token withdrawn {seen_after:.2f} s after kill -9")
            assert seen_after < 5.0  # the transport's close, not the 10 s heartbeat timeout
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
    finally:
        learner.close()
