"""The embedded cluster behind ``saavn up``: router, learner, K sim workers and the evaluator as local processes.

* the children are started, restarted after a crash (the learner with ``--resume``) and stopped by
  :class:`~services.app.supervisor.Supervisor`; the run fails only when a child's restart budget is spent;
* each child's stdout/stderr goes to ``RUN_DIR/logs/<name>.log``; ports, pids and logs are in ``RUN_DIR/cluster.json``;
* one live progress line is built from what the services put on the bus (learner/worker heartbeats, eval results);
* the run ends when the learner reaches ``--steps`` (it checkpoints and exits), or on Ctrl-C / SIGTERM (the learner
  checkpoints on SIGTERM); then the evaluator is asked for a final evaluation on the test split and its table printed.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from saavn_common.atomic import atomic_write_text
from saavn_common.bus.security import child_bus_args, operator_bus_config, prepare_run_certs
from saavn_common.bus.session import close_session, free_port
from services.app.cluster_watch import BusWatch
from saavn_common.errors import UserError
from saavn_common.evaluation.envs import DEFAULT_ENVS, column_label, parse_env_names
from saavn_common.evaluation.results import ResultsStore
from saavn_common.evaluation.table import render_table
from saavn_common.rl.variants import parse_variant
from services.app.join_bundle import parse_listen, router_listen, write_bundle
from services.app.supervisor import Child, ClusterError, Supervisor
from saavn_common.tensorboard_log import open_hint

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
    """sim worker processes on this machine (with remote_workers: dist.chunks_per_update unless --set)."""
    remote_workers: int = 0
    """sim workers expected from other machines (`saavn join`, a Slurm job's worker steps; needs listen): counted in
    dist.chunks_per_update, so synchronous pacing waits for one chunk from each of them too, and in the progress
    line. workers may then be 0 (router, learner and evaluator here, every worker elsewhere)."""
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
    eval_envs: str | None = None
    """the evaluator's periodic environments (default: its own, clean and the attacked ones); e.g. 'clean' when only
    the validation checkpoint selection (checkpoints/best.pt, by clean SPL) is wanted during training."""
    final_eval: bool = True
    """ask the evaluator for the test split once the learner is done, and print the table."""
    final_eval_timeout_s: float = 900.0
    """longest wait for the final evaluation's results."""
    last_eval_timeout_s: float = 900.0
    """without the final evaluation: once the learner is done, the longest wait for the evaluator to finish the
    validation it is running (and the last version's, when due), so best.pt has seen the run's last scheduled
    points; before, stopping at once cut them (0 = stop at once)."""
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
    pin_cpus: bool = False
    """pin the learner to one CPU and the router, sim workers and evaluator to the others (needs >= 2 CPUs), so
    actors never take the learner's core. For many-core hosts: on 2 CPUs it did not help (0.76-0.79 of the
    learner ceiling against 0.80-0.81 unpinned, docs/results.md 'Speed: distributed system')."""
    restart_budget: int = 5
    """restarts allowed per child after crashes (backoff 1 s, 2 s, 4 s ... 30 s) before the run fails."""
    listen: str | None = None
    """HOST:PORT: the router also listens there, for sim workers on other machines (mutual TLS as always; the
    router certificate carries HOST); RUN_DIR/join.json is their bundle for `saavn join`."""
    insecure: bool = False
    """plain TCP without certificates or access control (default: the run's own throwaway CA in RUN_DIR/certs,
    mutual TLS on every link, the router's deny-by-default ACL)."""
    log_max_mb: int = 50
    """a child's log rolls over at this size (logs/<child>.log.1 ... .3 kept), so a long run's logs stay bounded."""
    progress_every_s: float = 5.0
    """without a terminal: seconds between progress lines (a terminal gets one line rewritten in place)."""

    @property
    def all_workers(self) -> int:
        """every sim worker of the run: this machine's and the remote ones."""
        return self.workers + self.remote_workers


def cpu_split(pin: bool) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(learner CPUs, everyone else's) for ``--pin-cpus``: the learner gets the last CPU this process may use, the
    others the rest; ((), ()) when not pinning or with a single CPU (pinning would then only serialise)."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or len(allowed) < 2:
        if pin:
            log.warning("--pin-cpus needs at least 2 CPUs (this process may use %d): not pinning", len(allowed))
        return (), ()
    return (allowed[-1],), tuple(allowed[:-1])


def check_out_dir(out: Path) -> None:
    """``--out`` must be (or become) a directory: a regular file at it or at any folder above it is one line."""
    for p in (out, *out.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                raise UserError(f"--out {out}: {p} is not a directory" if p != out else
                                f"--out {out} is a file, not a run directory")
            return


def port_picker():
    """A function giving free TCP ports, never the same one twice. Every port of a run is picked before any child
    binds one, so the OS may hand out one free port twice: a worker's metrics port once equalled the router's, and
    that worker exited as a user error."""
    taken: set[int] = set()

    def pick() -> int:
        while (port := free_port()) in taken:
            pass
        taken.add(port)
        return port

    return pick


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
    from saavn_common.data.generate.presets import PRESETS as DATA_PRESETS
    if not allow_make:
        what = "does not exist" if not root.exists() else "holds no complete data set"
        raise UserError(f"--data-root {root} {what}; check the path, or pass --make-data to generate the "
                        f"{preset} preset there")
    if preset not in DATA_PRESETS:
        raise UserError(f"--data-root {root} holds no complete data set and preset {preset!r} cannot be generated; "
                        f"run `saavn data make --preset tiny --out {root}` or point --data-root at a tree")
    from saavn_common.data.generate.make import make_dataset
    print(f"generating the {preset} data set into {root} (resumable) ...", file=sys.stderr, flush=True)
    make_dataset(preset, root)
    return root


def learner_options(o: UpOptions, run_id: str, data_root: Path, out: Path):
    """The learner child's options from `saavn up`'s: its --set gains chunks_per_update = --workers (synchronous:
    one chunk per worker per update) and envs_per_worker = --num-envs, unless the user set them."""
    from services.learner.options import LearnerOptions

    sets = list(o.overrides)
    keys = {s.split("=", 1)[0].strip() for s in sets}
    if "dist.chunks_per_update" not in keys:
        sets.insert(0, f"dist.chunks_per_update={o.all_workers}")
    if o.num_envs is not None and "dist.envs_per_worker" not in keys:
        # --num-envs is environments per worker: the run config's one owner of that number is
        # dist.envs_per_worker, which the learner counts updates with and serves to the workers (their K)
        sets.insert(0, f"dist.envs_per_worker={o.num_envs}")
    return LearnerOptions(run_id=run_id, data_root=data_root, out=out, variant=o.variant, steps=o.steps,
                          preset=o.preset, seed=o.seed, device=o.device, set=sets, config=o.config_file,
                          resume=o.resume, expect_workers=o.all_workers)


def check_counts(opts: UpOptions) -> None:
    """The counts of `saavn up` a user can get wrong: workers here (0 only when all are remote), steps, budget."""
    for flag, value, lo in (("--workers", opts.workers, 0 if opts.remote_workers else 1),
                            ("--remote-workers", opts.remote_workers, 0), ("--steps", opts.steps, 1),
                            ("--restart-budget", opts.restart_budget, 0)):
        if value < lo:
            raise UserError(f"{flag} must be >= {lo}")
    if opts.remote_workers and not opts.listen:
        raise UserError("--remote-workers needs --listen HOST:PORT (the address those workers connect to)")


def evaluator_finishes(o: UpOptions) -> bool:
    """Without the final evaluation the evaluator stops by itself after the learner's last version
    (--exit-when-done), and ``saavn up`` waits for that (last_eval_timeout_s)."""
    return not o.final_eval and o.last_eval_timeout_s > 0


def finishers(o: UpOptions) -> tuple[str, ...]:
    """The children whose exit 0 means done, not a crash to restart."""
    return ("learner", "evaluator") if evaluator_finishes(o) else ("learner",)


def last_validation(sup: Supervisor, watch: BusWatch, o: UpOptions) -> None:
    """Let the evaluator finish its validation of the run's last versions before everything stops (bounded)."""
    ev = sup.children.get("evaluator")
    if ev is None or not evaluator_finishes(o):
        return
    print("saavn up: the learner is done; waiting for the evaluator's last validation", file=sys.stderr, flush=True)
    end = time.monotonic() + o.last_eval_timeout_s
    busy_t = time.monotonic()  # the last time the evaluator said it was evaluating (or had not said yet)
    try:
        while not ev.done and time.monotonic() < end:
            sup.poll(finished_ok=finishers(o))
            beats = watch.latest("evaluator", window_s=5.0)
            if not beats or any(hb.status == "evaluating" for hb in beats):
                busy_t = time.monotonic()
            elif time.monotonic() - busy_t > 15.0:
                return  # idle, yet it did not stop: it missed the learner's last heartbeat; nothing is cut
            time.sleep(0.5)
    except ClusterError as exc:  # training is done and checkpointed: a failed last validation does not fail it
        print(f"saavn up: the last validation did not finish: {exc}", file=sys.stderr, flush=True)
        return
    if not ev.done:
        print(f"saavn up: the evaluator's last validation took over {o.last_eval_timeout_s:g} s; stopping it",
              file=sys.stderr, flush=True)


class Cluster:
    """Starts the run's processes under a :class:`Supervisor`, watches the bus (:class:`BusWatch`), and prints the
    progress line and the final table."""

    def __init__(self, opts: UpOptions) -> None:
        check_counts(opts)
        self.opts = opts
        self.out = Path(opts.out)
        if (self.out / "checkpoint.pt").exists() and not opts.resume:
            raise UserError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        self.run_id = opts.run_id or run_id_for(self.out)
        self.data_root = Path(opts.data_root) if opts.data_root else Path("data") / opts.preset
        self.sup = Supervisor(opts.restart_budget, on_change=self._write_manifest, log_max_bytes=opts.log_max_mb << 20)
        self.session = self.bus = self.watch = None

    # -------------------------------------------------------------------------------------------- processes
    def _learner_options(self):
        return learner_options(self.opts, self.run_id, self.data_root, self.out)

    def preflight(self) -> None:
        """The user's mistakes a child would meet — ``--out``, the config (preset, ``--config``, ``--set``), the
        variant, ``--data-root`` — found here, before any child starts or any file is written: one ``error:`` line,
        exit 2 (not a child's exit code after the router and learner started and certs/ were made)."""
        check_out_dir(self.out)
        if self.opts.listen:
            parse_listen(self.opts.listen)
        cfg = self._learner_options().resolve_config()  # ConfigError naming the key, as the learner would
        if not parse_variant(cfg.variant).trains:
            raise UserError("variant 'random' has nothing to train; evaluate it with `saavn train --local`")
        if self.opts.eval_envs:  # the evaluator child would exit 2 on it, after the start
            parse_env_names(self.opts.eval_envs)
        if self.opts.data_root is not None and not self.opts.make_data:
            ensure_data(self.data_root, self.opts.preset, allow_make=False)  # a typo is an error, not 200 MB

    def _children(self) -> None:
        """Each child's command line comes from its own options dataclass (services/<role>/options.py)."""
        from services.evaluator.options import EvaluatorOptions
        from services.sim_worker.options import WorkerOptions

        o = self.opts
        distinct_port = port_picker()
        self.port = distinct_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        hosts, extra_listen = router_listen(o.listen)
        self.certs = None if o.insecure else prepare_run_certs(self.out, hosts=hosts)  # reused on --resume
        if o.listen:
            self.join_bundle = write_bundle(self.out, self.run_id, extra_listen[1], self.certs, o.preset)
        secure = child_bus_args(self.certs, o.insecure)
        bus = ("--connect", self.endpoint, *secure)
        common = dict(run_id=self.run_id, data_root=self.data_root)

        learner_cpus, actor_cpus = cpu_split(o.pin_cpus)

        def child(name: str, make, nice: int = 0) -> Child:
            port = distinct_port()
            cpus = learner_cpus if name == "learner" else actor_cpus
            return self.sup.add(Child(name, make(port), self.out / "logs" / f"{name}.log", metrics_port=port,
                                      nice=nice, cpus=cpus))

        child("router", lambda port: [sys.executable, "-m", "saavn_common.bus.router", "--listen", self.endpoint,
                                      *extra_listen, *secure, "--metrics-port", str(port)])
        learner = self._learner_options()
        lc = child("learner", lambda port: dataclasses.replace(learner, metrics_port=port).command(*bus))
        # a crashed learner continues its checkpoint
        lc.restart_cmd = dataclasses.replace(learner, metrics_port=lc.metrics_port, resume=True).command(*bus)
        for i in range(o.workers):
            # seeds derived from the run's seed (not the random worker ids), so a rerun samples the same envs; the
            # rest of a distributed run's randomness is timing (which version a chunk meets), not reproducible
            child(f"sim_worker-{i + 1}", lambda port, i=i: WorkerOptions(
                **common, seed=o.seed * 1000 + i + 1, metrics_port=port).command(*bus),  # K: the served config's
                  nice=o.actor_nice)
        child("evaluator", lambda port: EvaluatorOptions(
            **common, out=self.out, every=o.eval_every, episodes=o.eval_episodes, metrics_port=port,
            exit_when_done=evaluator_finishes(o),
            **({"envs": o.eval_envs} if o.eval_envs else {})).command(*bus),
              nice=o.actor_nice)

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
                "certs": str(self.certs) if self.certs else None,
                "children": [{"name": c.name, "pid": c.proc.pid if c.proc else None, "log": str(c.log_path),
                              "metrics_port": c.metrics_port, "cmd": c.cmd, "restarts": c.restarts}
                             for c in self.sup.children.values()]}
        atomic_write_text(self.out / "cluster.json", json.dumps(info, indent=1))

    def _start(self) -> None:
        from saavn_common.bus.channels import RunBus
        from saavn_common.bus.session import open_session

        self.sup.spawn(self.sup["router"])
        self._wait_router(self.sup["router"])
        for c in self.sup.children.values():
            if c.name != "router":
                self.sup.spawn(c)
        self._write_manifest()
        self.session = open_session(operator_bus_config(self.endpoint, self.certs, self.opts.insecure))
        self.bus = RunBus(self.session, self.run_id)
        self.watch = BusWatch(self.bus, self.opts.all_workers, self.opts.steps)
        remote = f" + {self.opts.remote_workers} remote" if self.opts.remote_workers else ""
        print(f"saavn up: run {self.run_id}, {self.opts.workers}{remote} worker(s), router {self.endpoint}, "
              f"logs in {self.out / 'logs'}", file=sys.stderr, flush=True)
        print(f"saavn up: TensorBoard: {open_hint(self.out)}", file=sys.stderr, flush=True)
        if self.opts.listen:
            print(f"saavn up: other machines join with `saavn join {self.join_bundle} --data-root DIR` (router on "
                  f"{self.opts.listen}; the bundle holds the worker key: copy it privately)", file=sys.stderr, flush=True)

    # -------------------------------------------------------------------------------------------- main
    def _follow(self, tty: bool) -> None:
        """The progress line until the learner has finished (its children are polled: a crash restarts one)."""
        learner, last_print = self.sup["learner"], 0.0
        while True:
            time.sleep(0.5)
            self.sup.poll(finished_ok=finishers(self.opts))
            if learner.done:
                break
            self.watch.write_targets(self.out / "prometheus_targets.json")
            if tty:
                print("\r\033[K" + self.watch.progress_line(), end="", file=sys.stderr, flush=True)
            elif time.monotonic() - last_print >= self.opts.progress_every_s:
                print(self.watch.progress_line(), file=sys.stderr, flush=True)
                last_print = time.monotonic()
        if tty:
            print(file=sys.stderr)
        print(self.watch.progress_line(), file=sys.stderr, flush=True)

    def _final(self) -> str | None:
        """The final evaluation on the run's test split, when the learner reached its steps → that split."""
        hb = self.watch.learner_state()
        if not (self.opts.final_eval and hb is not None and hb.done) or "evaluator" not in self.sup.children:
            return None
        split = json.loads((self.out / "config.json").read_text()).get("eval_split", "test_telephone")

        def supervised() -> bool:  # a crashed evaluator is restarted while we wait (ClusterError: budget spent)
            self.sup.poll(finished_ok=finishers(self.opts))
            return True
        got = self.watch.final_evaluation(split, self.opts.eval_episodes, self.opts.final_eval_timeout_s, supervised,
                                          envs=",".join(DEFAULT_ENVS))   # all, whatever --eval-envs narrowed
        return split if got else None

    def run(self) -> int:
        o = self.opts
        self.preflight()
        self.out.mkdir(parents=True, exist_ok=True)
        ensure_data(self.data_root, o.preset, allow_make=o.make_data or o.data_root is None)
        self._children()
        interrupted = {"sig": None}

        def on_signal(signum, _frame):
            interrupted["sig"] = signum
            raise KeyboardInterrupt
        old = signal.signal(signal.SIGTERM, on_signal)
        tty = sys.stderr.isatty()
        rc, split = 0, None
        try:
            self._start()
            self._follow(tty)
            last_validation(self.sup, self.watch, self.opts)
            split = self._final()
        except KeyboardInterrupt:
            print(("\n" if tty else "") + "saavn up: stopping (the learner writes a checkpoint) ...", file=sys.stderr,
                  flush=True)
            rc = 130 if interrupted["sig"] in (None, signal.SIGINT) else 143
        except ClusterError as exc:
            print(("\n" if tty else "") + f"error: {exc}", file=sys.stderr, flush=True)
            rc = 1
        finally:
            signal.signal(signal.SIGTERM, old)
            self.sup.stop()
            if self.bus is not None:
                close_session(self.session, self.bus)
        self._report(rc, split)
        return rc

    def _report(self, rc: int, split: str | None) -> None:
        """The final table (the evaluator's own rendering of its results file, baseline row included)."""
        if rc == 0 and split is not None:
            rows = ResultsStore(self.out / "eval").rows
            print(f"final evaluation on {split}, the trained agent against the random baseline:")
            variant = parse_variant(run_variant(self.out, self.opts.variant))
            print(render_table(rows, split, labels={r.env: column_label(r.env, variant) for r in rows}))
            print(scenes_line(self.out, self.data_root, split))
        table = self.out / "eval" / "table.md"
        if table.is_file():
            print(f"evaluation history: {table}")
        have = [n for n in ("checkpoint.pt", "curve.jsonl", "learning_curve.png", "eval/", "tensorboard/",
                            "recordings/", "logs/") if (self.out / n.rstrip("/")).exists()]
        print(f"run directory: {self.out}" + (f" ({', '.join(have)})" if have else ""))
        if (self.out / "tensorboard").is_dir():
            print(f"TensorBoard: {open_hint(self.out)}")


def scenes_line(out: Path, data_root: Path, split: str) -> str:
    """Which houses the final table's episodes play in, against the run's training split (seen / unseen)."""
    from saavn_common.data import SoundSpacesData
    from saavn_common.data.check import scene_relation, scenes_sentence

    cfg = json.loads((out / "config.json").read_text())
    data = SoundSpacesData(data_root, cfg.get("dataset", "mp3d"))
    return scenes_sentence(scene_relation(data, cfg.get("train_split", "train_telephone"), split))


def run_variant(out: Path, default: str) -> str:
    """The variant the run in ``out`` trains (its config.json), else ``default``."""
    try:
        return json.loads((out / "config.json").read_text()).get("variant", default)
    except (OSError, ValueError):
        return default
