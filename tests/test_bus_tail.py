"""``saavn tail`` prints, as the operator, what the routes let an operator hear on a real (mTLS + ACL) router."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus
from saavn_common.bus.session import BusConfig, free_port, open_session
from services.app import bus_tail

from test_bus_router import start_router

ROOT = Path(__file__).resolve().parents[1]
RUN = "tail1"


def open_as(role: str, port: int, deadline_s: float = 10.0):
    end = time.monotonic() + deadline_s
    while True:
        try:
            return open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=1.0, role=role))
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def test_tail_prints_heartbeats_and_eval_results_an_operator_may_hear_and_nothing_else():
    port = free_port()
    router = start_router(port)
    stop = threading.Event()
    sessions = []
    try:
        learner, evaluator = open_as("learner", port), open_as("evaluator", port)
        sessions += [learner, evaluator]
        lb, eb = RunBus(learner, RUN), RunBus(evaluator, RUN)

        def chatter() -> None:   # until tail has what it waits for (its subscriptions take a moment to reach)
            seq = 0
            while not stop.is_set():
                lb.heartbeat(wire.Heartbeat(run_id=RUN, role="learner", id="learner-0", seq=seq, policy_version=7))
                eb.publish_eval(wire.EvalResult(run_id=RUN, policy_version=7, split="val", env="clean", episodes=4,
                                                metrics={"spl": 0.5}))
                seq += 1
                time.sleep(0.2)
        threading.Thread(target=chatter, daemon=True).start()
        res = subprocess.run([sys.executable, "-m", "services.app.cli", "tail", "--run-id", RUN, "--connect",
                              f"tcp/127.0.0.1:{port}", "--count", "6", "--seconds", "60"],
                             cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        rows = [json.loads(ln) for ln in res.stdout.splitlines()]
        assert len(rows) == 6
        types = {r["type"] for r in rows}
        assert types == {"heartbeat", "eval"}, types   # both arrive, and nothing an operator may not hear
        hb = next(r for r in rows if r["type"] == "heartbeat")
        assert hb["key"] == f"saavn/{RUN}/heartbeat/learner/learner-0" and hb["policy_version"] == 7
        ev = next(r for r in rows if r["type"] == "eval")
        assert ev["key"] == f"saavn/{RUN}/eval/clean" and ev["metrics"] == {"spl": 0.5}
    finally:
        stop.set()
        time.sleep(0.3)
        for s in sessions:
            s.close()
        router.terminate()
        router.wait(timeout=10)


def test_tail_names_the_types_an_operator_hears_for_an_unknown_one():
    res = subprocess.run([sys.executable, "-m", "services.app.cli", "tail", "--run-id", RUN, "--type", "chunk"],
                         cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    heard = sorted({tag for tag, _ in bus_tail.heard()})   # from the routes: a new message needs no edit here
    assert {"eval", "heartbeat"} <= set(heard) and "chunk" not in heard
    assert res.stderr.strip().splitlines() == [
        f"saavn tail: unknown message type 'chunk' (an operator hears: {', '.join(heard)})"]


def test_tail_shows_the_learners_checkpoint_note_through_the_access_list():
    port = free_port()
    router = start_router(port)
    stop = threading.Event()
    learner = None
    try:
        learner = open_as("learner", port)
        lb = RunBus(learner, RUN)

        def notes() -> None:
            while not stop.is_set():
                lb.put(wire.CheckpointNote(run_id=RUN, version=12, step=6144, size=1234, seconds=0.05))
                time.sleep(0.2)
        threading.Thread(target=notes, daemon=True).start()
        res = subprocess.run([sys.executable, "-m", "services.app.cli", "tail", "--run-id", RUN, "--connect",
                              f"tcp/127.0.0.1:{port}", "--type", "checkpoint", "--count", "1", "--seconds", "60"],
                             cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        [row] = [json.loads(ln) for ln in res.stdout.splitlines()]
        assert row["key"] == f"saavn/{RUN}/checkpoint" and (row["version"], row["step"], row["size"]) == (12, 6144, 1234)
    finally:
        stop.set()
        time.sleep(0.3)
        if learner is not None:
            learner.close()
        router.terminate()
        router.wait(timeout=10)
