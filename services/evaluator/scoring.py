"""Scoring one weight version: each requested environment evaluated (the shared ``evaluation/rollouts.py:evaluate``),
the random-policy reference once per split and env, results appended to ``RUN_DIR/eval/`` and published on the bus,
sampled episodes recorded to MCAP, the table and plot redrawn."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from saavn_common.atomic import atomic_write_text
from saavn_common.bus.channels import RunBus
from saavn_common.bus.recording import Recorder
from saavn_common.bus.wire import EvalResult, Weights, WireError
from saavn_common.config import to_dict
from saavn_common.data import SoundSpacesData
from saavn_common.device import resolve_device
from saavn_common.errors import ConfigError
from saavn_common.evaluation import envs as envmod
from saavn_common.rl.checkpoint import write_checkpoint
from saavn_common.evaluation.episode_sampler import EpisodeSampler
from saavn_common.evaluation.results import BASELINE, BASELINE_VERSION, ResultRow, ResultsStore
from saavn_common.evaluation.table import render_report
from saavn_common.evaluation.rollouts import evaluate
from saavn_common.rl.parts import RunParts
from saavn_common.tensorboard_log import RunBoard

from .plot import plot_learning_curve
from .runspec import RunSpec, needs_attacker

log = logging.getLogger("saavn.evaluator")


@dataclass
class Request:
    """One evaluation to do: a decoded version, where and how."""

    weights: Weights
    split: str
    envs: list[str]
    episodes: int
    reason: str
    request_id: str = ""
    """Control.request of an on-demand evaluation (echoed by its results)."""


class Scorer:
    """The data, networks and result store of one evaluator; ``score(request)`` evaluates one version."""

    def __init__(self, opts, spec: RunSpec, bus: RunBus, metrics, instance_id: str, stop: threading.Event) -> None:
        self.opts, self.spec, self.bus, self.metrics, self.id, self.stop = opts, spec, bus, metrics, instance_id, stop
        cfg = spec.cfg
        dataset = opts.dataset or cfg.dataset
        # scores must not depend on how far a lazy tree's background synthesis got: exact, synchronous RIRs here
        self.data = SoundSpacesData(opts.data_root, dataset, background_rirs=False, missing_rirs=cfg.missing_rirs)
        metrics.data.watch(self.data)
        splits = self.data.splits()
        self.split = opts.split or spec.default_split(splits)
        if self.split not in splits:
            raise ConfigError(f"--split {self.split!r} is not in {opts.data_root} ({dataset}); has: {', '.join(splits)}")
        self.env_names = envmod.parse_env_names(opts.envs)
        self.eval_envs = envmod.resolve(self.env_names, cfg.env, spec.variant, cfg.num_attackers,
                                        sounds=self.data.sounds)
        skipped = sorted(set(self.env_names) - {e.name for e in self.eval_envs})
        if skipped:
            log.info("variant %s learns no attacker heads: skipping env(s) %s", cfg.variant, ", ".join(skipped))
        if not self.eval_envs:
            raise ConfigError("--envs: none of the named evaluation envs applies to this run")
        probe_cfg = envmod.env_config(envmod.LEARNED if needs_attacker(spec) else "clean", cfg.env, spec.variant,
                                      cfg.num_attackers)
        self.device = resolve_device(opts.device)
        self.models = RunParts.build(cfg, self.data, self.device, split=self.split, env_cfg=probe_cfg)
        self.models.close_env()  # a probe: its spaces shaped the nets; each evaluation steps its own envs
        self.models.agent.eval()
        if self.models.attacker is not None:
            self.models.attacker.eval()
        self.eval_dir = Path(opts.out) / "eval"
        self.store = ResultsStore(self.eval_dir)
        self.board = RunBoard(opts.out, "eval")  # RUN_DIR/tensorboard/eval: every metric per env per version
        self.best = self._read_best()

    def score(self, req: Request) -> list[ResultRow] | None:
        """Evaluate one version on every env of the request (results written as each env finishes); None when the
        weights do not fit the networks or the split is missing (logged)."""
        w = req.weights
        try:
            self.models.load_weights(w)
        except WireError as exc:
            log.error("weights v%d do not fit this run's networks: %s", w.version, exc)
            return None
        if req.split not in self.data.splits():
            log.error("evaluation split %r is not in the data; has %s", req.split, ", ".join(self.data.splits()))
            return None
        cfg = self.spec.cfg
        eval_envs = envmod.resolve(req.envs, cfg.env, self.spec.variant, cfg.num_attackers, sounds=self.data.sounds)
        log.info("evaluating v%d (%s, %d steps) on %s: %s, %d episodes each", w.version, req.reason, w.steps,
                 req.split, ", ".join(e.name for e in eval_envs), req.episodes)
        day = time.strftime("%Y-%m-%d", time.gmtime())  # one folder a day: a week-long run is not 20 000 files in one
        rec = Recorder(Path(self.opts.out) / "recordings" / day,
                       f"evaluator-v{w.version:06d}-{req.split}-{int(time.time() * 1000)}") if self.opts.record else None
        rows: list[ResultRow] = []
        try:
            if cfg.variant != BASELINE:  # first, so the reference is on disk before this version's results go out
                missing = [e for e in eval_envs if not self.store.has_baseline(req.split, e.name)]
                if missing and not self.stop.is_set():
                    self._baseline(missing, req)
            for env in eval_envs:
                rows.append(self._env(w, env, req, rec))
        finally:
            if rec is not None:
                rec.close()
        # a run started from another run's agent (init_agent) publishes those weights as update 0: not this run's
        borrowed = bool(getattr(cfg, "init_agent", "")) and w.update == 0
        if req.reason == "scheduled" and req.split == self.split and not borrowed:
            self._keep_best(w, rows)
        self.write_reports()
        return rows

    # --- the best validation checkpoint (the paper selects the test checkpoint by validation SPL) ---------------------
    def _read_best(self) -> dict | None:
        try:
            return json.loads((self.eval_dir / "best.json").read_text())
        except (OSError, ValueError):
            return None

    def _keep_best(self, w: Weights, rows: list[ResultRow]) -> None:
        """``checkpoints/best.pt`` (these nets, loadable by read_checkpoint) and ``eval/best.json`` when this
        version's clean-env SPL on the validation split beats every earlier one."""
        row = next((r for r in rows if r.env == "clean"), rows[0] if rows else None)
        self.best = self._read_best()  # the file, not a cached copy: a restarted learner may have set it aside
        if row is None or (self.best is not None and row.metric("spl") <= float(self.best["spl"])):
            return
        best = {"version": w.version, "steps": w.steps, "epoch": w.epoch, "split": row.split, "env": row.env,
                "spl": row.metric("spl"), "success": row.metric("success"), "episodes": row.episodes}
        m = self.models
        write_checkpoint(Path(self.opts.out) / "checkpoints" / "best.pt",
                         {"agent": m.agent.state_dict(), "attacker": m.attacker.state_dict() if m.attacker else None,
                          "config": to_dict(self.spec.cfg), "best": best})
        atomic_write_text(self.eval_dir / "best.json", json.dumps(best, indent=1))
        self.best = best
        log.info("best validation checkpoint so far: v%d (%s SPL %.3f) -> checkpoints/best.pt", w.version, row.env,
                 best["spl"])

    def _env(self, w: Weights, env: envmod.EvalEnv, req: Request, rec: Recorder | None) -> ResultRow:
        cfg = self.spec.cfg
        sampler = EpisodeSampler(env.name, req.split, w.version, min(self.opts.record, req.episodes), self.stop)
        t0 = time.monotonic()
        with torch.no_grad():
            agg = evaluate(self.data, req.split, env.cfg, self.models.agent,
                           self.models.attacker if env.uses_attacker_net else None, req.episodes, self.opts.num_envs,
                           cfg.seed + 1, self.device, cfg.eval_deterministic, observer=sampler)
        dt = time.monotonic() - t0
        row = ResultRow.from_aggregate(agg, run_id=self.bus.run_id, policy_version=w.version, split=req.split,
                                       env=env.name, variant=cfg.variant, steps=w.steps, duration_s=dt)
        self.store.add([row])
        self.board.eval_result(req.split, env.name, w.steps, w.version, row.metrics)
        result = EvalResult(run_id=self.bus.run_id, policy_version=w.version, split=req.split, env=env.name,
                            episodes=row.episodes, metrics={**row.metrics, "steps": w.steps, "duration_s": dt},
                            variant=cfg.variant, evaluator_id=self.id, request=req.request_id)
        try:
            self.bus.publish_eval(result)
        except Exception as exc:  # a closed session while stopping: the files still have the row
            log.warning("could not publish the eval result of %s: %s", env.name, exc)
        self.metrics.record_result(env.name, req.split, w.version, row.episodes, row.metrics, dt)
        if rec is not None:
            rec.write_eval({"policy_version": w.version, "env": env.name, "split": req.split,
                            "metrics": row.metrics, "steps": w.steps, "variant": cfg.variant})
            for episode, scene in sampler.records:
                rec.write_episode(episode, scene)
        log.info("v%d %-10s SPL %.3f±%.3f  SR %.3f  R_mean %.2f±%.2f  (%d episodes, %.1f s)", w.version, env.name,
                 row.metric("spl"), row.metric("spl_se"), row.metric("success"), row.metric("r_mean"),
                 row.metric("r_mean_se"), row.episodes, dt)
        return row

    def _baseline(self, envs: list[envmod.EvalEnv], req: Request) -> None:
        """The random policy with perfect stopping (once per split): the reference row of the table, like the paper's
        'Random'. It acts on nothing it hears or sees, so an attacker (fixed, random or learned) cannot change one of
        its episodes: one rollout in the clean env is its row for every env. Rolling it out in each attacked env
        gave the same numbers, at the price of synthesising RIRs for attacker positions on a lazy tree (42 min
        before the first evaluation of an mp3d-like run, docs/results.md)."""
        cfg = self.spec.cfg
        clean = envmod.resolve(["clean"], cfg.env, self.spec.variant, cfg.num_attackers, sounds=self.data.sounds)[0]
        t0 = time.monotonic()
        agg = evaluate(self.data, req.split, clean.cfg, None, None, req.episodes, self.opts.num_envs, cfg.seed + 1,
                       self.device)
        dt = time.monotonic() - t0
        self.store.add([ResultRow.from_aggregate(agg, run_id=self.bus.run_id, policy_version=BASELINE_VERSION,
                                                 split=req.split, env=env.name, variant=BASELINE, steps=-1,
                                                 duration_s=dt) for env in envs])
        row = self.store.rows[-1]
        log.info("baseline SPL %.3f  SR %.3f  R_mean %.2f  (random policy, perfect stopping: one clean rollout, the "
                 "reference of %s)", row.metric("spl"), row.metric("success"), row.metric("r_mean"),
                 ", ".join(e.name for e in envs))

    def write_reports(self) -> None:
        self.board.flush()
        text = render_report(self.store.rows, self.opts.table_rows, self.spec.variant)
        atomic_write_text(self.eval_dir / "table.md", text)
        plot_learning_curve(self.store.rows, self.eval_dir / "learning_curve.png", self.split,
                            f"{self.spec.cfg.variant}: evaluation on {self.split} ({self.bus.run_id})")
        log.info("evaluation table (%s):\n%s", self.eval_dir / "table.md", text)
