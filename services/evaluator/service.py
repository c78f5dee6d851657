"""The evaluator service: follows weight versions and scores every E-th one in the clean and attacked envs.

Threads: zenoh's callbacks only stash the newest weights payload / queue a control request and set an event;
one evaluation thread decodes, loads and evaluates (so a long evaluation never blocks the bus, and versions that
arrive meanwhile are skipped: when it is free again it takes the newest); the main thread heartbeats.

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
from dataclasses import dataclass, field
from pathlib import Path

import torch

from saavn_common.atomic import atomic_write_text
from saavn_common.bus.channels import RunBus
from saavn_common.bus.recording import Recorder
from saavn_common.bus.telemetry import EvaluatorMetrics
from saavn_common.bus.wire import Control, EvalResult, Heartbeat, Weights, WireError, decode
from saavn_common.data import SoundSpacesData
from saavn_common.env.vector import VectorEnv
from saavn_common.errors import ConfigError, UserError
from saavn_common.rl.evaluation import evaluate
from saavn_common.service import Heartbeater, instance_id

from . import envs as envmod
from .plot import plot_learning_curve
from .results import BASELINE, BASELINE_VERSION, ResultRow, ResultsStore
from .runspec import RunSpec, build_nets, load_weights, needs_attacker
from .sampling import EpisodeSampler, Interrupted
from .table import render_report

log = logging.getLogger("saavn.evaluator")


@dataclass
class EvaluatorOptions:
    run_id: str
    data_root: Path
    out: Path
    envs: list[str] = field(default_factory=lambda: list(envmod.DEFAULT_ENVS))
    split: str | None = None
    """None: the validation split matching the run's training split."""
    every: int = 1
    episodes: int = 50
    num_envs: int = 4
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    record: int = 2
    """sampled full episodes recorded per env and version (0 = none)."""
    dataset: str | None = None
    table_rows: int = 20
    heartbeat_s: float = 1.0
    instance_id: str = ""


@dataclass
class Request:
    """One evaluation to do: a decoded version, where and how."""

    weights: Weights
    split: str
    envs: list[str]
    episodes: int
    reason: str


class Evaluator:
    def __init__(self, opts: EvaluatorOptions, bus: RunBus, spec: RunSpec,
                 metrics: EvaluatorMetrics | None = None) -> None:
        self.opts, self.bus, self.spec, self.metrics = opts, bus, spec, metrics
        self.id = opts.instance_id or instance_id("evaluator")
        self.stop = threading.Event()
        self._wake = threading.Event()
        self._lock = threading.Lock()
        self._pending: bytes | None = None   # newest weights payload not looked at yet
        self._requests: queue.Queue[Control] = queue.Queue(maxsize=16)   # on-demand evaluations (Control "eval")
        self._current: Weights | None = None  # the newest decoded version
        self.status = "starting"
        self.evaluations = 0
        self._hb_seq = 0
        self.final_version: int | None = None  # the learner's last version, once its heartbeat says done
        self._final_t = 0.0
        cfg = spec.cfg
        dataset = opts.dataset or cfg.dataset
        self.data = SoundSpacesData(opts.data_root, dataset)
        splits = self.data.splits()
        self.split = opts.split or spec.default_split(splits)
        if self.split not in splits:
            raise ConfigError(f"--split {self.split!r} is not in {opts.data_root} ({dataset}); has: {', '.join(splits)}")
        self.env_names = envmod.parse_env_names(opts.envs)
        self.eval_envs = envmod.resolve(self.env_names, cfg.env, spec.variant, cfg.num_attackers)
        skipped = sorted(set(self.env_names) - {e.name for e in self.eval_envs})
        if skipped:
            log.info("variant %s learns no attacker heads: skipping env(s) %s", cfg.variant, ", ".join(skipped))
        if not self.eval_envs:
            raise ConfigError("--envs: none of the named evaluation envs applies to this run")
        probe_cfg = envmod.env_config(envmod.LEARNED if needs_attacker(spec) else "clean", cfg.env, spec.variant,
                                      cfg.num_attackers)
        probe = VectorEnv(self.data, self.split, 1, probe_cfg, seed=cfg.seed)
        self.models = build_nets(spec, probe, opts.device)
        probe.close()
        self.models.agent.eval()
        if self.models.attacker is not None:
            self.models.attacker.eval()
        self.eval_dir = Path(opts.out) / "eval"
        self.store = ResultsStore(self.eval_dir)
        done = self.store.evaluated(self.split)
        self.last_version: int | None = max(done) if done else None

    # --- bus callbacks (zenoh threads: stash and return) ------------------------------------------------------------
    def on_weights(self, _key: str, payload: bytes) -> None:
        with self._lock:
            self._pending = payload
        self._wake.set()

    def on_control(self, _key: str, payload: bytes) -> None:
        try:
            ctl = decode(payload, Control, run_id=self.bus.run_id)
        except WireError as exc:
            log.warning("ignoring a bad control message: %s", exc)
            return
        if ctl.target not in ("all", "evaluator", self.id):
            return
        if ctl.command == "stop":
            log.info("stop requested by control message")
            self.request_stop()
        elif ctl.command == "eval":
            try:
                self._requests.put_nowait(ctl)
            except queue.Full:
                log.warning("dropping an on-demand evaluation request: %d already queued", self._requests.qsize())
            self._wake.set()

    def on_heartbeat(self, _key: str, payload: bytes) -> None:
        """The learner's heartbeat says ``done`` at its --steps: evaluate its last version (when due), then stop."""
        try:
            hb = decode(payload, Heartbeat, run_id=self.bus.run_id)
        except WireError:
            return
        if hb.role == "learner" and hb.done and self.final_version is None:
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

    def request_stop(self) -> None:
        self.stop.set()
        self._wake.set()

    # --- weights ---------------------------------------------------------------------------------------------------
    def _take_pending(self) -> Weights | None:
        with self._lock:
            data, self._pending = self._pending, None
        if data is None:
            return None
        try:
            w = decode(data, Weights, run_id=self.bus.run_id)
        except WireError as exc:
            log.warning("ignoring weights that do not decode: %s", exc)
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
        except Exception:
            log.exception("evaluation thread failed")
            self.stop.set()

    def _next_request(self) -> Request | None:
        w = self._current
        try:
            args = self._requests.get_nowait()
        except queue.Empty:
            args = None
        if args is not None:
            if w is None:
                log.warning("on-demand evaluation requested before any weights arrived; ignored")
                return None
            envs = envmod.parse_env_names(args.envs) if args.envs else self.env_names
            return Request(w, args.split or self.split, envs, int(args.episodes or
                                                                              self.opts.episodes), "requested")
        if w is not None and self.due(w.version):
            return Request(w, self.split, self.env_names, self.opts.episodes, "scheduled")
        return None

    def run_request(self, req: Request) -> list[ResultRow]:
        """Evaluate one version on every env of the request; results are written as each env finishes."""
        w = req.weights
        try:
            load_weights(self.models, w)
        except WireError as exc:
            log.error("weights v%d do not fit this run's networks: %s", w.version, exc)
            if req.reason == "scheduled":
                self.last_version = w.version
            return []
        if req.split not in self.data.splits():
            log.error("evaluation split %r is not in the data; has %s", req.split, ", ".join(self.data.splits()))
            return []
        cfg = self.spec.cfg
        eval_envs = envmod.resolve(req.envs, cfg.env, self.spec.variant, cfg.num_attackers)
        self.status = "evaluating"
        steps = w.steps
        log.info("evaluating v%d (%s, %s steps) on %s: %s, %d episodes each", w.version, req.reason,
                 steps if steps >= 0 else "?", req.split, ", ".join(e.name for e in eval_envs), req.episodes)
        rec = Recorder(Path(self.opts.out) / "recordings",
                       f"evaluator-v{w.version:06d}-{req.split}-{int(time.time() * 1000)}") if self.opts.record else None
        rows: list[ResultRow] = []
        try:
            if cfg.variant != BASELINE:  # first, so the reference is on disk before this version's results go out
                for env in eval_envs:
                    if not self.stop.is_set() and not self.store.has_baseline(req.split, env.name):
                        self._evaluate_baseline(w, env, req)
            for env in eval_envs:
                rows.append(self._evaluate_env(w, env, req, steps, rec))
        finally:
            if rec is not None:
                rec.close()
            self.status = "running"
        if req.split == self.split and req.reason == "scheduled":
            self.last_version = w.version
        self.evaluations += 1
        self.write_reports()
        return rows

    def _evaluate_env(self, w: Weights, env: envmod.EvalEnv, req: Request, steps: int,
                      rec: Recorder | None) -> ResultRow:
        cfg = self.spec.cfg
        sampler = EpisodeSampler(env.name, req.split, w.version, min(self.opts.record, req.episodes), self.stop)
        t0 = time.monotonic()
        with torch.no_grad():
            agg = evaluate(self.data, req.split, env.cfg, self.models.agent,
                           self.models.attacker if env.uses_attacker_net else None, req.episodes, self.opts.num_envs,
                           cfg.seed + 1, self.opts.device, cfg.eval_deterministic, observer=sampler)
        dt = time.monotonic() - t0
        row = ResultRow.from_aggregate(agg, run_id=self.bus.run_id, policy_version=w.version, split=req.split,
                                       env=env.name, variant=cfg.variant, steps=steps, duration_s=dt)
        self.store.add([row])
        result = EvalResult(run_id=self.bus.run_id, policy_version=w.version, split=req.split, env=env.name,
                            episodes=row.episodes, metrics={**row.metrics, "steps": steps, "duration_s": dt},
                            variant=cfg.variant, evaluator_id=self.id)
        try:
            self.bus.publish_eval(result)
        except Exception as exc:  # a closed session while stopping: the files still have the row
            log.warning("could not publish the eval result of %s: %s", env.name, exc)
        if self.metrics is not None:
            self.metrics.record_result(env.name, req.split, w.version, row.episodes, row.metrics, dt)
        if rec is not None:
            rec.write_eval({"policy_version": w.version, "env": env.name, "split": req.split,
                            "metrics": row.metrics, "steps": steps, "variant": cfg.variant})
            for episode, scene in sampler.records:
                rec.write_episode(episode, scene)
        log.info("v%d %-10s SPL %.3f±%.3f  SR %.3f  R_mean %.2f±%.2f  (%d episodes, %.1f s)", w.version, env.name,
                 row.metric("spl"), row.metric("spl_se"), row.metric("success"), row.metric("r_mean"),
                 row.metric("r_mean_se"), row.episodes, dt)
        return row

    def _evaluate_baseline(self, w: Weights, env: envmod.EvalEnv, req: Request) -> None:
        """The random policy with perfect stopping in the same env (once per split and env): the reference row of
        the table, like the paper's 'Random'. In the learned-attacker env it faces this version's attacker."""
        cfg = self.spec.cfg
        t0 = time.monotonic()
        agg = evaluate(self.data, req.split, env.cfg, None, self.models.attacker if env.uses_attacker_net else None,
                       req.episodes, self.opts.num_envs, cfg.seed + 1, self.opts.device)
        row = ResultRow.from_aggregate(agg, run_id=self.bus.run_id, policy_version=BASELINE_VERSION,
                                       split=req.split, env=env.name, variant=BASELINE, steps=-1,
                                       duration_s=time.monotonic() - t0)
        self.store.add([row])
        log.info("baseline %-10s SPL %.3f  SR %.3f  R_mean %.2f  (random policy, perfect stopping)", env.name,
                 row.metric("spl"), row.metric("success"), row.metric("r_mean"))

    def write_reports(self) -> None:
        text = render_report(self.store.rows, self.opts.table_rows, self.spec.variant)
        atomic_write_text(self.eval_dir / "table.md", text)
        plot_learning_curve(self.store.rows, self.eval_dir / "learning_curve.png", self.split,
                            f"{self.spec.cfg.variant}: evaluation on {self.split} ({self.bus.run_id})")
        log.info("evaluation table (%s):\n%s", self.eval_dir / "table.md", text)

    # --- liveness -------------------------------------------------------------------------------------------------
    def heartbeat_state(self) -> dict:
        """The Heartbeat fields for ``saavn_common.service.Heartbeater``."""
        version = self._current.version if self._current is not None else -1
        status = self.status if self._current is not None or self.status == "stopping" else "waiting_weights"
        last = self.last_version if self.last_version is not None else -1
        return {"status": status, "policy_version": version,
                "counters": {"evaluations": self.evaluations, "last_evaluated_version": last}}

    def follow(self) -> None:
        """Run until stopped: the evaluation thread works, heartbeats come from their own thread."""
        beats = Heartbeater(self.bus, "evaluator", self.id, self.heartbeat_state, self.opts.heartbeat_s,
                            metrics_port=(self.metrics.port or 0) if self.metrics else 0)
        worker = threading.Thread(target=self.work_loop, name="evaluator-work", daemon=True)
        self.status = "running"
        worker.start()
        try:
            self.stop.wait()
        finally:
            self.status = "stopping"
            self.request_stop()
            worker.join(timeout=30)
            beats.beat()  # the last one says 'stopping'
            beats.close()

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
