"""The embedded cluster behind ``saavn up``: router, learner, K sim workers and the evaluator as local processes.

* the children are started, restarted after a crash (the learner with ``--resume``) and stopped by
  :class:`~saavn_common.supervisor.Supervisor`; the run fails only when a child's restart budget is spent;
* each child's stdout/stderr goes to ``RUN_DIR/logs/<name>.log``; ports, pids and logs are in ``RUN_DIR/cluster.json``;
* one live progress line is built from what the services put on the bus (learner/worker heartbeats, eval results);
* the run ends when the learner reaches ``--steps`` (it checkpoints and exits), or on Ctrl-C / SIGTERM (the learner
  checkpoints on SIGTERM); then the evaluator is asked for a final evaluation on the test split and its table printed.
"""

from __future__ import annotations

import json
import logging
import re
import signal
import socket
import sys
import threading
import time
import types
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from .atomic import atomic_write_text
from .supervisor import Child, ClusterError, Supervisor
from .errors import UserError

log = logging.getLogger("saavn.cluster")


@dataclass
class UpOptions:
    """`saavn up`: the embedded cluster on this machine."""

    out: Path
    """run directory (checkpoint, curve, eval/, recordings/, logs/, cluster.json)."""
    preset: str = "tiny"
    """training preset (nets, PPO) and, for generated data, the data preset of data/<preset>."""
    variant: str = "saavn:PVC"
    """training variant (avn, saavn:P|V|C|PVC[,V=..,C=..], idl, sa-mdp)."""
    workers: int = 2
    """sim worker processes (also dist.chunks_per_update unless --set)."""
    steps: int = 20_000
    """environment steps to train."""
    data_root: Path | None = None
    """default data/<preset>, generated (resumably) when missing or incomplete; a --data-root given by the user is
    generated only with make_data (a typo must not silently make 200 MB of data somewhere)."""
    make_data: bool = False
    """generate the data preset at an explicit --data-root that is missing or incomplete."""
    config_file: str | None = None
    """YAML/TOML/JSON file of ClusterConfig keys."""
    overrides: list[str] = field(default_factory=list)
    """--set key=value overrides, applied last."""
    num_envs: int | None = None
    """environments per worker (default: the run config's num_envs split over the workers, dist.envs_per_worker)."""
    eval_every: int = 5
    """the evaluator scores every E-th weight version (validation split)."""
    eval_episodes: int = 8
    """episodes per evaluation environment (periodic and final)."""
    final_eval: bool = True
    """ask the evaluator for the test split once the learner is done, and print the table."""
    final_eval_timeout_s: float = 900.0
    """longest wait for the final evaluation's results."""
    device: str = "auto"
    """learner device (auto: CUDA when present)."""
    seed: int = 0
    """the run's seed."""
    run_id: str | None = None
    """bus run id (None: from the run directory's name)."""
    resume: bool = False
    """continue the run in out from its checkpoint."""
    actor_nice: int = 10
    """scheduling niceness added to sim workers and the evaluator: on a machine with few cores the learner's update
    (the throughput ceiling) keeps its core, and actors sample with the CPU it leaves (0 = equal priority)."""
    restart_budget: int = 5
    """restarts allowed per child after crashes (backoff 1 s, 2 s, 4 s ... 30 s) before the run fails."""
    progress_every_s: float = 5.0
    """without a terminal: seconds between progress lines (a terminal gets one line rewritten in place)."""


def run_id_for(out: Path) -> str:
    rid = re.sub(r"[^A-Za-z0-9_.-]", "-", Path(out).resolve().name).strip("-._") or "run"
    return rid[:64] if rid[0].isalnum() else ("run-" + rid)[:64]


def ensure_data(root: Path, preset: str, allow_make: bool = True) -> Path:
    """A complete tree at ``root``: generated with ``make_dataset`` (resumable) when missing or incomplete, if
    ``allow_make``; otherwise a UserError naming the flag that would."""
    manifest = root / "manifest.json"
    if manifest.is_file():
        try:
            status = json.loads(manifest.read_text()).get("status", "complete")
        except (OSError, ValueError):
            status = "incomplete"
        if status == "complete":
            return root
    elif (root / "metadata").is_dir():
        return root  # a real SoundSpaces tree (no manifest)
    from .data.generate.presets import PRESETS as DATA_PRESETS
    if not allow_make:
        what = "does not exist" if not root.exists() else "holds no complete data set"
        raise UserError(f"--data-root {root} {what}; check the path, or pass --make-data to generate the "
                        f"{preset} preset there")
    if preset not in DATA_PRESETS:
        raise UserError(f"--data-root {root} holds no complete data set and preset {preset!r} cannot be generated; "
                        f"run `saavn data make --preset tiny --out {root}` or point --data-root at a tree")
    from .data.generate.make import make_dataset
    print(f"generating the {preset} data set into {root} (resumable) ...", file=sys.stderr, flush=True)
    make_dataset(preset, root)
    return root


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Cluster:
    def __init__(self, opts: UpOptions) -> None:
        if opts.workers < 1:
            raise UserError("--workers must be >= 1")
        if opts.steps < 1:
            raise UserError("--steps must be >= 1")
        if opts.restart_budget < 0:
            raise UserError("--restart-budget must be >= 0")
        self.opts = opts
        self.out = Path(opts.out)
        if (self.out / "checkpoint.pt").exists() and not opts.resume:
            raise UserError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        self.run_id = opts.run_id or run_id_for(self.out)
        self.data_root = Path(opts.data_root) if opts.data_root else Path("data") / opts.preset
        self.sup = Supervisor(opts.restart_budget, on_change=self._write_manifest)
        self.heartbeats: dict[tuple[str, str], tuple[object, float]] = {}
        self.evals: list[tuple[object, float]] = []
        self._lock = threading.Lock()
        self.samples: deque[tuple[float, int]] = deque(maxlen=64)
        self.session = self.bus = None
        self.t0 = time.monotonic()

    # -------------------------------------------------------------------------------------------- processes
    def _commands(self) -> None:
        o, py = self.opts, sys.executable
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        common = ["--connect", self.endpoint, "--run-id", self.run_id, "--data-root", str(self.data_root)]
        logs = self.out / "logs"
        sets = list(o.overrides)
        if not any(s.split("=", 1)[0].strip() == "dist.chunks_per_update" for s in sets):
            sets.insert(0, f"dist.chunks_per_update={o.workers}")  # synchronous: one chunk per worker per update

        def child(name: str, cmd: list[str], nice: int = 0) -> Child:
            c = Child(name, cmd, logs / f"{name}.log", metrics_port=_free_port(), nice=nice)
            c.cmd += ["--metrics-port", str(c.metrics_port)]
            return self.sup.add(c)

        child("router", [py, "-m", "saavn_common.bus.router", "--listen", self.endpoint])
        learner = [py, "-m", "services.learner", *common, "--variant", o.variant, "--steps", str(o.steps),
                   "--out", str(self.out), "--preset", o.preset, "--seed", str(o.seed), "--device", o.device]
        for s in sets:
            learner += ["--set", s]
        if o.config_file:
            learner += ["--config", str(o.config_file)]
        if o.num_envs:
            learner += ["--num-envs", str(o.num_envs)]
        if o.resume:
            learner.append("--resume")
        lc = child("learner", learner)
        lc.restart_cmd = lc.cmd + ([] if o.resume else ["--resume"])  # a crashed learner continues its checkpoint
        for i in range(o.workers):
            # seeds derived from the run's seed (not the random worker ids), so a rerun samples the same envs; the
            # rest of a distributed run's randomness is timing (which version a chunk meets), not reproducible
            w = [py, "-m", "services.sim_worker", *common, "--seed", str(o.seed * 1000 + i + 1)]
            if o.num_envs:
                w += ["--num-envs", str(o.num_envs)]
            child(f"sim_worker-{i + 1}", w, nice=o.actor_nice)
        child("evaluator", [py, "-m", "services.evaluator", *common, "--out", str(self.out), "--device", "cpu",
                            "--every", str(o.eval_every), "--episodes", str(o.eval_episodes)], nice=o.actor_nice)

    def _wait_router(self, c: Child, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.sup.poll()
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.1)
        raise ClusterError(f"router did not listen on {self.endpoint} within {timeout_s:.0f} s (see {c.log_path})")

    def _write_manifest(self) -> None:
        info = {"run_id": self.run_id, "endpoint": self.endpoint, "data_root": str(self.data_root),
                "children": [{"name": c.name, "pid": c.proc.pid if c.proc else None, "log": str(c.log_path),
                              "metrics_port": c.metrics_port, "cmd": c.cmd, "restarts": c.restarts}
                             for c in self.sup.children.values()]}
        atomic_write_text(self.out / "cluster.json", json.dumps(info, indent=1))

    # -------------------------------------------------------------------------------------------- bus side
    def _open_bus(self) -> None:
        from .bus.channels import RunBus
        from .bus.session import BusConfig, open_session

        self.session = open_session(BusConfig(mode="client", connect=[self.endpoint], shared_memory=False))
        self.bus = RunBus(self.session, self.run_id)
        self.bus.subscribe_heartbeats(self._on_heartbeat)
        self.bus.subscribe_eval(self._on_eval)

    def _on_heartbeat(self, _key: str, payload: bytes) -> None:
        from .bus import wire
        try:
            hb = wire.decode(payload, wire.Heartbeat, run_id=self.run_id)
        except wire.WireError:
            return
        with self._lock:
            self.heartbeats[(hb.role, hb.id)] = (hb, time.monotonic())
            if hb.role == "learner":
                self.samples.append((time.monotonic(), hb.steps))

    def _on_eval(self, _key: str, payload: bytes) -> None:
        from .bus import wire
        try:
            res = wire.decode(payload, wire.EvalResult, run_id=self.run_id)
        except wire.WireError:
            return
        with self._lock:
            self.evals.append((res, time.monotonic()))

    def _latest(self, role: str, window_s: float = 10.0) -> list:
        now = time.monotonic()
        with self._lock:
            return [hb for (r, _), (hb, t) in self.heartbeats.items() if r == role and now - t < window_s
                    and hb.status != "stopping"]

    def learner_state(self):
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
        step, target = hb.steps, hb.steps_target or self.opts.steps
        workers = self._latest("sim_worker")
        running = [w for w in workers if w.status in ("running", "waiting_weights")]  # synchronous pacing waits
        vers = ",".join(f"v{w.policy_version}" for w in sorted(running, key=lambda w: w.id))
        line = (f"[{el:5.0f}s] step {step}/{target} ({100 * step / max(target, 1):.0f}%)  "
                f"{self.steps_per_s():6.0f} steps/s  v{hb.policy_version}  lag {hb.lag:.1f}  "
                f"workers {len(running)}/{self.opts.workers}" + (f" ({vers})" if vers else ""))
        with self._lock:
            evals = [e for e, _ in self.evals]
        if evals:
            v = max(e.policy_version for e in evals)
            at = {e.env: e for e in evals if e.policy_version == v}
            e = at.get("clean") or next(iter(at.values()))
            line += (f"  eval v{v} {e.env}: SR {float(e.metrics.get('success', float('nan'))):.2f} "
                     f"SPL {float(e.metrics.get('spl', float('nan'))):.2f}")
        return line

    # -------------------------------------------------------------------------------------------- final eval
    def final_evaluation(self, split: str, episodes: int) -> list:
        """Ask the evaluator for the test split on the newest version; wait for its results (bounded)."""
        from .bus import wire

        ev = self.sup.children.get("evaluator")
        if ev is None or not ev.alive:
            return []
        t_req = time.monotonic()
        self.bus.send_control(wire.Control(run_id=self.run_id, command="eval", target="evaluator",
                                           split=split, episodes=episodes))
        end = t_req + self.opts.final_eval_timeout_s
        print(f"final evaluation on {split} ({episodes} episodes per environment) ...", file=sys.stderr, flush=True)
        while time.monotonic() < end and ev.alive:
            time.sleep(0.5)
            with self._lock:
                got = [(e, t) for e, t in self.evals if t >= t_req and e.split == split]
                hb = self.heartbeats.get(next((k for k in self.heartbeats if k[0] == "evaluator"), ("", "")))
            if not got or hb is None:
                continue
            last = max(t for _, t in got)
            status, t_hb = hb[0].status, hb[1]
            if t_hb > last + 0.5 and status != "evaluating" and time.monotonic() - last > 1.5:
                return [e for e, _ in got]
        with self._lock:
            got = [e for e, t in self.evals if t >= t_req and e.split == split]
        if not got:
            print("warning: no final evaluation results arrived (see logs/evaluator.log)", file=sys.stderr)
        return got

    # -------------------------------------------------------------------------------------------- main
    def run(self) -> int:
        o = self.opts
        self.out.mkdir(parents=True, exist_ok=True)
        ensure_data(self.data_root, o.preset, allow_make=o.make_data or o.data_root is None)
        self._commands()
        interrupted = {"sig": None}

        def on_signal(signum, _frame):
            interrupted["sig"] = signum
            raise KeyboardInterrupt
        old = signal.signal(signal.SIGTERM, on_signal)
        tty = sys.stderr.isatty()
        rc = 0
        finished: tuple[str, ...] = ()
        results: list = []
        try:
            try:
                self.sup.spawn(self.sup["router"])
                self._wait_router(self.sup["router"])
                for c in self.sup.children.values():
                    if c.name != "router":
                        self.sup.spawn(c)
                self._write_manifest()
                self._open_bus()
                print(f"saavn up: run {self.run_id}, {o.workers} worker(s), router {self.endpoint}, "
                      f"logs in {self.out / 'logs'}", file=sys.stderr, flush=True)
                learner = self.sup["learner"]
                last_print = 0.0
                while True:
                    time.sleep(0.5)
                    self.sup.poll(finished_ok=("learner",))
                    if learner.done:
                        finished = ("learner",)
                        break
                    now = time.monotonic()
                    if tty:
                        print("\r\033[K" + self.progress_line(), end="", file=sys.stderr, flush=True)
                    elif now - last_print >= o.progress_every_s:
                        print(self.progress_line(), file=sys.stderr, flush=True)
                        last_print = now
                if tty:
                    print(file=sys.stderr)
                print(self.progress_line(), file=sys.stderr, flush=True)
                hb = self.learner_state()
                done = hb is not None and hb.done
                if o.final_eval and done:
                    cfg = json.loads((self.out / "config.json").read_text())
                    self.sup.poll(finished)
                    results = self.final_evaluation(cfg.get("eval_split", "test_telephone"), o.eval_episodes)
            except KeyboardInterrupt:
                if tty:
                    print(file=sys.stderr)
                print("saavn up: stopping (the learner writes a checkpoint) ...", file=sys.stderr, flush=True)
                rc = 130 if interrupted["sig"] in (None, signal.SIGINT) else 143
            except ClusterError as exc:
                if tty:
                    print(file=sys.stderr)
                print(f"error: {exc}", file=sys.stderr, flush=True)
                rc = 1
        finally:
            signal.signal(signal.SIGTERM, old)
            self.sup.stop()
            if self.bus is not None:
                self.bus.close()
                self.session.close()
        if rc == 0 and results:
            print(format_eval_table(self._baseline_rows(results[0].split) + list(results), self._variant()))
        table = self.out / "eval" / "table.md"
        if table.is_file():
            print(f"evaluation history: {table}")
        have = [n for n in ("checkpoint.pt", "curve.jsonl", "learning_curve.png", "eval/", "recordings/", "logs/")
                if (self.out / n.rstrip("/")).exists()]
        print(f"run directory: {self.out}" + (f" ({', '.join(have)})" if have else ""))
        return rc

    def _baseline_rows(self, split: str) -> list:
        """The evaluator's random-policy reference rows for ``split`` (policy_version -1) from its results file."""
        path = self.out / "eval" / "results.jsonl"
        rows = []
        try:
            for line in path.read_text().splitlines():
                d = json.loads(line)
                if d.get("variant") == "random" and d.get("split") == split:
                    rows.append(types.SimpleNamespace(env=d["env"], policy_version=-1, split=split,
                                                      episodes=int(d["episodes"]),
                                                      metrics={k: float("nan") if v is None else v
                                                               for k, v in d["metrics"].items()}))
        except (OSError, ValueError, KeyError):
            return []
        return rows

    def _variant(self) -> str:
        try:
            return json.loads((self.out / "config.json").read_text()).get("variant", self.opts.variant)
        except (OSError, ValueError):
            return self.opts.variant


def format_eval_table(results: list, variant: str) -> str:
    """Rows = policy version, columns = environments, cells 'SPL / R_mean (SR)' (the paper's Table 2 layout)."""
    envs: list[str] = []
    for r in results:
        if r.env not in envs:
            envs.append(r.env)
    versions = sorted({r.policy_version for r in results})
    split = results[0].split
    cells = {(r.policy_version, r.env): r for r in results}

    def cell(r) -> str:
        m = r.metrics
        return f"{float(m.get('spl', float('nan'))):.3f} / {float(m.get('r_mean', float('nan'))):.2f} " \
               f"({float(m.get('success', float('nan'))):.2f})"
    head = [f"{variant} on {split}"] + envs
    rows = [["random (baseline)" if v < 0 else f"v{v}"] + [cell(cells[(v, e)]) if (v, e) in cells else "–" for e in envs] for v in versions]
    widths = [max(len(str(x[i])) for x in [head] + rows) for i in range(len(head))]
    line = lambda xs: "  ".join(str(x).ljust(w) for x, w in zip(xs, widths))  # noqa: E731
    n = results[-1].episodes
    return "\n".join([f"final evaluation: SPL / R_mean (SR), {n} episodes per environment",
                      line(head), line(["-" * w for w in widths]), *map(line, rows)])
