"""The evaluator service: follows weight versions and scores every E-th one in the clean and attacked envs.

Threads: zenoh's callbacks only stash the newest weights payload / queue a control request and set an event;
one evaluation thread decodes, loads and evaluates (so a long evaluation never blocks the bus, and versions that
arrive meanwhile are skipped: when it is free again it takes the newest); the main thread waits for the stop.

Outputs per evaluated env: an ``EvalResult`` on ``saavn/<run>/eval/<env>``, a row in
``RUN_DIR/eval/results.{jsonl,csv}``, Prometheus gauges; per evaluated version: ``RUN_DIR/eval/table.md`` (the
paper's Table 2 layout, also logged), ``RUN_DIR/eval/learning_curve.png`` and an MCAP file of sampled episodes
under ``RUN_DIR/recordings`` (``saavn episodes render RUN_DIR`` draws them).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

from saavn_common.bus.channels import RunBus
from saavn_common.telemetry import EvaluatorMetrics
from saavn_common.bus.wire import Control, Heartbeat, Weights
from saavn_common.errors import UserError
from saavn_common.evaluation import envs as envmod
from saavn_common.evaluation.episode_sampler import Interrupted
from saavn_common.evaluation.results import ResultRow
from saavn_common.service import Inbox, Service

from .options import EvaluatorOptions
from .runspec import RunSpec, run_config, weights_from_run_dir
from .scoring import Request, Scorer

log = logging.getLogger("saavn.evaluator")


class Evaluator(Service):
    """Follows the run's weights; the evaluation itself is :class:`~.scoring.Scorer`'s."""

    ROLE = "evaluator"

    def __init__(self, bus: RunBus, opts: EvaluatorOptions, stop: threading.Event) -> None:
        super().__init__(bus, opts, stop, EvaluatorMetrics)
        self.opts: EvaluatorOptions = opts
        self._wake = threading.Event()
        self.inbox = Inbox()   # newest weights payloads not looked at yet
        self._requests: queue.Queue[Control] = queue.Queue(maxsize=16)   # on-demand evaluations (Control "eval")
        self._current: Weights | None = None  # the newest decoded version
        self.evaluations = 0
        self.final_version: int | None = None  # the learner's last version, once its heartbeat says done
        self._final_t = 0.0
        self.last_version: int | None = None
        self.failure: UserError | None = None  # a user mistake met by the evaluation thread (e.g. a bad sound file)
        self.served = ""  # the request id of the last on-demand evaluation finished (heartbeat `served`)
        self.template: dict | None = None  # the networks' weights template, from set-up on
        self._request_ids: set[str] = set()  # queued or done: a re-sent request (same id) is not evaluated twice

    # --- start-up ----------------------------------------------------------------------------------------------------

    def setup(self) -> bool:
        """The run's configuration from the learner, then the data, envs and networks to score with."""
        cfg = run_config(self.bus, self.opts, self.stop)
        if cfg is None:
            return False  # stopped while waiting
        self.adopt_heartbeat(cfg)
        self.spec = RunSpec.from_config(cfg)
        self.scorer = Scorer(self.opts, self.spec, self.bus, self.metrics, self.id, self.stop)
        self.split, self.env_names = self.scorer.split, self.scorer.env_names
        self.template = self.scorer.models.weights_template
        done = self.scorer.store.evaluated(self.split)
        self.last_version = max(done) if done else None
        return True

    def loop(self) -> int:
        if self.opts.once:
            data = self.bus.fetch_latest_weights(timeout_s=self.opts.wait_s)
            if data is None:
                raise UserError(f"no weights served for run {self.bus.run_id} within {self.opts.wait_s:g} s")
            self.once(data)
            return 0
        self.bus.subscribe_weights(self.on_weights)
        if self.opts.exit_when_done:
            self.bus.subscribe_heartbeats(self.on_heartbeat)
        self.offer(self.bus.fetch_latest_weights(timeout_s=2.0))  # a late joiner starts from the current version
        log.info("evaluator %s following run %s: split %s, envs %s, every %d version(s), %d episodes", self.id,
                 self.bus.run_id, self.split, ",".join(e.name for e in self.scorer.eval_envs), self.opts.every,
                 self.opts.episodes)
        worker = threading.Thread(target=self.work_loop, name="evaluator-work", daemon=True)
        self.status = "running"
        worker.start()
        self.stop.wait()
        self._wake.set()
        worker.join(timeout=30)
        if self.failure is not None:
            raise self.failure  # one `error:` line and exit 2 from service_main, not a thread's traceback
        return 0

    # --- bus callbacks (zenoh threads: stash and return) ------------------------------------------------------------
    def on_weights(self, _key: str, payload: bytes) -> None:
        self.inbox.put(payload)
        self._wake.set()

    def on_command(self, ctl: Control) -> None:
        super().on_command(ctl)
        if ctl.command == "eval":
            if ctl.request and ctl.request in self._request_ids:
                return  # the asker re-sent it (it could not know we had it): one request, evaluated once
            try:
                self._requests.put_nowait(ctl)
                if ctl.request:
                    self._request_ids.add(ctl.request)
            except queue.Full:
                log.warning("dropping an on-demand evaluation request: %d already queued", self._requests.qsize())
        self._wake.set()

    def on_heartbeat(self, _key: str, payload: bytes) -> None:
        """The learner's heartbeat says ``done`` at its --steps: evaluate its last version (when due), then stop."""
        hb = self.decode(payload, Heartbeat, "heartbeat")
        if hb is not None and hb.role == "learner" and hb.done and self.final_version is None:
            log.info("the learner reached the run's step target at v%d: evaluating it, then stopping",
                     hb.policy_version)
            self.final_version, self._final_t = hb.policy_version, time.monotonic()
            self._wake.set()

    def finished(self) -> bool:
        """The learner is done and its last version has arrived (and was evaluated, if due); or it never came."""
        if self.final_version is None:
            return False
        cur = self._current
        return (cur is not None and cur.version >= self.final_version) or time.monotonic() - self._final_t > 60

    # --- weights -----------------------------------------------------------------------------------------------------
    def _take_pending(self) -> Weights | None:
        for data, _t in self.inbox.take():  # newest first: the newest that decodes
            # the workers' check once set up: weights of another architecture are refused (and counted) on arrival
            w = self.decode(data, Weights, "weights", template=self.template)
            if w is not None:
                break
        else:
            return None
        if self.last_version is not None and w.version < self.last_version:
            # a fresh learner in this run directory (versions restart): follow it from here
            log.warning("weights v%d are older than the last evaluated v%d: the learner restarted; following it",
                        w.version, self.last_version)
            self.last_version, self._current = None, None
        if self._current is None or w.version >= self._current.version:
            self._current = w
        return w

    def due(self, version: int) -> bool:
        """Every ``every`` versions: the first one seen, then each one at least ``every`` past the last evaluated."""
        return self.last_version is None or version >= self.last_version + self.opts.every

    def offer(self, data: bytes | None) -> None:
        """Hand a weights payload over as if it had arrived on the subscription (the start-up fetch)."""
        if data is not None:
            self.on_weights("", data)

    # --- the evaluation thread -----------------------------------------------------------------------------------------
    def work_loop(self) -> None:
        try:
            while not self.stop.is_set():
                self._wake.wait(0.5)
                self._wake.clear()
                self._take_pending()
                req = self._next_request()
                if req is None:
                    if self.finished():
                        log.info("the learner is done and nothing is left to evaluate: stopping")
                        self.stop.set()
                    continue
                self.run_request(req)
        except Interrupted:
            log.info("evaluation interrupted (stopping)")
        except UserError as exc:
            self.failure = exc
            self.stop.set()
        except Exception:
            log.exception("evaluation thread failed")
            self.stop.set()

    def _next_request(self) -> Request | None:
        w = self._current
        try:
            ctl = self._requests.get_nowait()
        except queue.Empty:
            ctl = None
        if ctl is not None:
            if w is None:  # nothing on the bus (the learner has finished): its last checkpoint, if we share its dir
                w = self._current = weights_from_run_dir(Path(self.opts.out), self.bus.run_id)
                if w is not None:
                    log.info("no weights on the bus: evaluating the run directory's checkpoint (v%d)", w.version)
            if w is None:
                log.warning("on-demand evaluation requested before any weights arrived; ignored")
                self._request_ids.discard(ctl.request)  # a re-sent one may find weights
                return None
            envs = envmod.parse_env_names(ctl.envs) if ctl.envs else self.env_names
            return Request(w, ctl.split or self.split, envs, ctl.episodes or self.opts.episodes, "requested",
                           request_id=ctl.request)
        if w is not None and self.due(w.version):
            return Request(w, self.split, self.env_names, self.opts.episodes, "scheduled")
        return None

    def run_request(self, req: Request) -> list[ResultRow]:
        self.status = "evaluating"
        try:
            rows = self.scorer.score(req)
        finally:
            self.status = "running"
        if req.reason == "scheduled" and (rows is None or req.split == self.split):
            self.last_version = req.weights.version  # weights that do not fit are not retried either
        if req.request_id:
            self.served = req.request_id  # done (also when it could not be scored: the asker stops waiting)
        if rows is None:
            return []
        self.evaluations += 1
        return rows

    def heartbeat_fields(self) -> dict:
        version = self._current.version if self._current is not None else -1
        status = self.status if self._current is not None or self.status == "stopping" else "waiting_weights"
        last = self.last_version if self.last_version is not None else -1
        return {"status": status, "policy_version": version, "served": self.served,
                "counters": {"evaluations": self.evaluations, "last_evaluated_version": last}}

    def once(self, weights_bytes: bytes) -> list[ResultRow]:
        """Evaluate one version on the configured split and envs (``--once``)."""
        self.offer(weights_bytes)
        w = self._take_pending()
        if w is None:
            raise UserError("the served weights could not be decoded (see the log)")
        rows = self.run_request(Request(w, self.split, self.env_names, self.opts.episodes, "once"))
        if not rows:
            raise UserError(f"weights v{w.version} could not be evaluated (see the log)")
        return rows
