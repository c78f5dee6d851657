"""Joining a run from another machine in two commands (issue 23): `saavn up --listen ADDR:PORT` in one network
namespace writes RUN_DIR/join.json; `saavn join join.json --data-root ...` in another namespace (its only way to
the router is the veth link, over mutual TLS with the run's own CA) starts a worker whose chunks the learner trains
on, and which exits with the run."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netns import NetnsPair
from proc_lines import Lines
from saavn_common.bus.recording import find_recordings, read_messages
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
ENV.pop("SAAVN_CERTS", None)  # saavn up makes the run's own CA; the joiner gets its part from the bundle


def read_targets(run: Path) -> list[dict]:
    """RUN_DIR/prometheus_targets.json now ([] while it is missing or being replaced)."""
    try:
        return json.loads((run / "prometheus_targets.json").read_text())
    except (OSError, ValueError):
        return []


@pytest.mark.timeout(420)
def test_a_worker_on_another_host_joins_a_saavn_up_run_with_its_bundle(small_tree, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    with NetnsPair() as net:
        procs: dict[str, subprocess.Popen] = {}
        try:
            listen = f"{net.addr_a}:7447"
            # one local worker and two chunks per update (one per version per worker): no update without the joiner
            procs["up"] = net.popen("a", [PY, "-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn",
                                          "--workers", "1", "--num-envs", "2", "--steps", "384", "--out", str(run),
                                          "--data-root", str(small_tree), "--listen", listen, "--no-final-eval",
                                          "--eval-every", "1000", "--set", "dist.chunks_per_update=2",
                                          "--set", "ppo.num_steps=16", "--set", "ppo.epochs=1",
                                          "--set", "env.max_steps=60"], cwd=tmp_path, env=ENV)
            up = Lines(procs["up"])
            up.wait_for("saavn join", 120)
            # the learner cannot update before the joiner's chunks arrive, so the run is held here until every local
            # service's heartbeat is a scrape target (a loaded machine can start the evaluator after a short run)
            seen_targets: list[dict] = []  # RUN_DIR/prometheus_targets.json as Prometheus would read it, while running
            end = time.monotonic() + 180
            while not {t["labels"]["job"] for t in seen_targets} >= {"learner", "sim_worker", "evaluator"}:
                assert procs["up"].poll() is None and time.monotonic() < end, "\n".join(up.lines[-30:])
                seen_targets += read_targets(run)
                time.sleep(0.5)
            bundle = run / "join.json"
            assert stat.S_IMODE(bundle.stat().st_mode) == 0o600  # it holds the worker's private key
            info = json.loads(bundle.read_text())
            assert info["endpoint"] == f"tcp/{listen}" and info["secure"] and "PRIVATE KEY" in info["key"]
            procs["join"] = net.popen("b", [PY, "-m", "services.app.cli", "join", str(bundle), "--data-root",
                                            str(small_tree), "--id-prefix", "remote", "--num-envs", "2",
                                            "--metrics", "--metrics-addr", "0.0.0.0",
                                            "--state-dir", str(tmp_path / "joiner")], cwd=tmp_path, env=ENV)
            join = Lines(procs["join"])
            join.wait_for("saavn join: run", 60)
            try:
                end = time.monotonic() + 300
                while procs["up"].poll() is None:
                    if time.monotonic() > end:
                        raise subprocess.TimeoutExpired("saavn up", 300)
                    seen_targets += read_targets(run)
                    time.sleep(0.5)
                rc_up = procs["up"].returncode
            except subprocess.TimeoutExpired:
                raise AssertionError("saavn up did not finish:\n" + "\n".join(up.lines[-30:]) + "\n--- join:\n"
                                     + "\n".join(join.lines[-20:])
                                     + (tmp_path / "joiner/logs/remote-1.log").read_text()[-3000:]) from None
            assert rc_up == 0, "\n".join(up.lines[-30:])
            assert procs["join"].wait(60) == 0, "\n".join(join.lines[-30:])  # the joined worker exits with the run
            assert any("the run reached its steps" in ln for ln in join.lines)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait(10)
    # saavn up wrote Prometheus file-based discovery from the heartbeats: the joined worker's endpoint is in it
    remote = [t for t in seen_targets if t["labels"]["saavn_instance"] == "remote-1"]
    assert {t["labels"]["job"] for t in seen_targets} >= {"learner", "sim_worker", "evaluator"}
    assert remote and remote[0]["labels"]["job"] == "sim_worker" and remote[0]["targets"][0].split(":")[1] != "0"
    updates = [m for _t, _ns, m in read_messages(find_recordings(run / "recordings"), ["/train/metrics"])]
    used = {w: sum(w in u["workers"] for u in updates) for w in ("remote-1",)}
    assert used["remote-1"] >= 3, (used, [u["workers"] for u in updates])  # the joiner's chunks were trained on
    certs = tmp_path / "joiner" / "certs"
    assert sorted(p.name for p in certs.iterdir()) == ["ca.crt", "sim_worker.crt", "sim_worker.key"]
    assert stat.S_IMODE(certs.stat().st_mode) == 0o700


def test_join_refuses_a_file_that_is_not_a_bundle_and_a_wildcard_listen(tmp_path, capsys):
    from services.app import cli

    bad = tmp_path / "join.json"
    bad.write_text(json.dumps({"format": "saavn-join/1", "run_id": "r", "endpoint": "tcp/10.0.0.1:7447",
                               "data_preset": "tiny", "secure": True, "ca": "x"}))
    assert cli.main(["join", str(bad), "--data-root", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lacks ca, cert, key" in err[0]
    assert cli.main(["up", "--steps", "10", "--out", str(tmp_path / "r"), "--listen", "0.0.0.0:7447"]) == 2
    assert "not a wildcard" in capsys.readouterr().err


def test_scrape_targets_list_live_instances_with_metrics_from_their_heartbeats():
    import socket

    from saavn_common.bus import wire
    from services.app.cluster_watch import BusWatch

    class Bus:  # what BusWatch subscribes with; the heartbeats are fed below as the bus would deliver them
        run_id = "r1"

        def subscribe_heartbeats(self, cb):
            self.hb = cb

        def subscribe_eval(self, cb):
            pass

    bus = Bus()
    watch = BusWatch(bus, workers=1, steps=10)
    for role, iid, host, port, status in (("sim_worker", "far-1", "gpu-node-7", 9102, "running"),
                                          ("sim_worker", "near-1", socket.gethostname(), 9150, "running"),
                                          ("sim_worker", "quiet", "x", 0, "running"),
                                          ("evaluator", "gone", "y", 9103, "stopping")):
        bus.hb("k", wire.encode(wire.Heartbeat(run_id="r1", role=role, id=iid, seq=1, status=status, host=host,
                                               metrics_port=port)))
    got = {t["labels"]["saavn_instance"]: t["targets"][0] for t in watch.scrape_targets()}
    assert got == {"far-1": "gpu-node-7:9102", "near-1": "127.0.0.1:9150"}  # no port: not scraped; stopping: gone
