"""What ``saavn up`` sees of its run on the bus: heartbeats and eval results → the live progress line, the
learner's state, and the final evaluation on the test split (requested from the evaluator, awaited, bounded)."""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Callable

from saavn_common.atomic import atomic_write_text
from saavn_common.bus import wire
from saavn_common.bus.channels import RunBus


HEARTBEAT_TTL_S = 30.0
"""an instance not heard from for this long is forgotten: a kill -9'd one never says 'stopping'."""


class BusWatch:
    """Subscribes to one run's heartbeats and eval results (zenoh threads only store them)."""

    def __init__(self, bus: RunBus, workers: int, steps: int) -> None:
        self.bus, self.workers, self.steps = bus, workers, steps
        self.heartbeats: dict[tuple[str, str], tuple[wire.Heartbeat, float]] = {}
        self.evals: list[tuple[wire.EvalResult, float]] = []
        self._lock = threading.Lock()
        self.samples: deque[tuple[float, int]] = deque(maxlen=64)
        self.t0 = time.monotonic()
        self._targets: list[dict] | None = None  # the scrape targets last written
        bus.subscribe_heartbeats(self._on_heartbeat)
        bus.subscribe_eval(self._on_eval)

    def _on_heartbeat(self, _key: str, payload: bytes) -> None:
        try:
            hb = wire.decode(payload, wire.Heartbeat, run_id=self.bus.run_id)
        except wire.WireError:
            return
        now = time.monotonic()
        with self._lock:
            self.heartbeats[(hb.role, hb.id)] = (hb, now)
            for k in [k for k, (_, t) in self.heartbeats.items() if now - t > HEARTBEAT_TTL_S]:
                del self.heartbeats[k]  # dead instances (a restart gets a new id) do not pile up or answer for it
            if hb.role == "learner":
                self.samples.append((time.monotonic(), hb.steps))

    def _on_eval(self, _key: str, payload: bytes) -> None:
        try:
            res = wire.decode(payload, wire.EvalResult, run_id=self.bus.run_id)
        except wire.WireError:
            return
        with self._lock:
            self.evals.append((res, time.monotonic()))

    def scrape_targets(self, window_s: float = 10.0) -> list[dict]:
        """Prometheus file-based service discovery (``file_sd_configs``) of every live instance that serves
        metrics, from its heartbeat (host, metrics port): workers that joined from other machines included, so no
        hand-edited ``static_configs``. An instance on this host is scraped on loopback (children bind it)."""
        here = socket.gethostname()[:255]
        now = time.monotonic()
        with self._lock:
            live = [hb for hb, t in self.heartbeats.values() if now - t < window_s and hb.status != "stopping"]
        return [{"targets": [f"{'127.0.0.1' if hb.host == here else hb.host}:{hb.metrics_port}"],
                 "labels": {"job": hb.role, "saavn_instance": hb.id, "saavn_host": hb.host,
                            "run_id": self.bus.run_id}}
                for hb in sorted(live, key=lambda h: (h.role, h.id)) if hb.metrics_port > 0]

    def write_targets(self, path: Path) -> None:
        """:meth:`scrape_targets` to ``path`` (atomically), when the set changed."""
        targets = self.scrape_targets()
        if targets != self._targets:
            self._targets = targets
            atomic_write_text(path, json.dumps(targets, indent=1))

    def latest(self, role: str, window_s: float = 10.0) -> list[wire.Heartbeat]:
        now = time.monotonic()
        with self._lock:
            return [hb for (r, _), (hb, t) in self.heartbeats.items() if r == role and now - t < window_s
                    and hb.status != "stopping"]

    def learner_state(self) -> wire.Heartbeat | None:
        """The learner's newest heartbeat (its last one, status 'stopping', says whether the run is done)."""
        with self._lock:
            hbs = [(t, hb) for (r, _), (hb, t) in self.heartbeats.items() if r == "learner"]
        return max(hbs, key=lambda x: x[0])[1] if hbs else None

    def steps_per_s(self) -> float:
        with self._lock:
            s = list(self.samples)
        now = time.monotonic()
        recent = [x for x in s if now - x[0] <= 15.0] or s[-2:]
        if len(recent) < 2 or recent[-1][0] <= recent[0][0]:
            return 0.0
        return (recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])

    def progress_line(self) -> str:
        hb = self.learner_state()
        el = time.monotonic() - self.t0
        if hb is None:
            return f"[{el:5.0f}s] starting: waiting for the learner ..."
        step, target = hb.steps, hb.steps_target or self.steps
        running = [w for w in self.latest("sim_worker") if w.status in ("running", "waiting_weights")]
        vers = ",".join(f"v{w.policy_version}" for w in sorted(running, key=lambda w: w.id))
        line = (f"[{el:5.0f}s] step {step}/{target} ({100 * step / max(target, 1):.0f}%)  "
                f"{self.steps_per_s():6.0f} steps/s  v{hb.policy_version}  lag {hb.lag:.1f}  "
                f"workers {len(running)}/{self.workers}" + (f" ({vers})" if vers else ""))
        with self._lock:
            evals = [e for e, _ in self.evals]
        if evals:
            v = max(e.policy_version for e in evals)
            at = {e.env: e for e in evals if e.policy_version == v}
            e = at.get("clean") or next(iter(at.values()))
            line += (f"  eval v{v} {e.env}: SR {float(e.metrics.get('success', float('nan'))):.2f} "
                     f"SPL {float(e.metrics.get('spl', float('nan'))):.2f}")
        return line

    def final_evaluation(self, split: str, episodes: int, timeout_s: float, alive: Callable[[], bool],
                         resend_s: float = 60.0, envs: str = "") -> bool:
        """Ask the evaluator for ``split`` on the newest version and wait (bounded, while ``alive()``) until a live
        evaluator's heartbeat says it *served* this request (its id). The request goes again to every evaluator
        instance that appears meanwhile (a restarted one knows nothing of it) and, in case it was lost, every
        ``resend_s`` while no live evaluator is busy; re-sent, it is still one request (same id). ``envs``: the
        environments to score (empty: the evaluator's own periodic list)."""
        request = uuid.uuid4().hex[:16]
        ctl = wire.Control(run_id=self.bus.run_id, command="eval", target="evaluator", split=split,
                           episodes=episodes, request=request, envs=envs)
        print(f"final evaluation on {split} ({episodes} episodes per environment) ...", file=sys.stderr, flush=True)
        t_req = time.monotonic()
        asked: set[str] = set()
        last_send = -1e9
        while time.monotonic() < t_req + timeout_s and alive():
            live = self.latest("evaluator", window_s=5.0)
            if any(hb.served == request for hb in live):
                return True
            new = {hb.id for hb in live} - asked
            idle = not any(hb.status == "evaluating" for hb in live)
            if last_send < 0 or new or (idle and time.monotonic() - last_send > resend_s):
                self.bus.send_control(ctl)
                asked |= new
                last_send = time.monotonic()
            time.sleep(0.5)
        print("warning: the final evaluation did not finish (see logs/evaluator.log)", file=sys.stderr)
        return False
