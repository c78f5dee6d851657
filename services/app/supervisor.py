"""Process supervision for ``saavn up``: start the cluster's children, restart the ones that crash, stop them all.

* children run in one process group of their own (terminal Ctrl-C reaches only ``saavn up``, which then stops them
  in order) and get SIGTERM from the kernel if ``saavn up`` itself dies (``PR_SET_PDEATHSIG``): never orphans;
* a child that exits with a non-zero code is restarted after a backoff (1 s, 2 s, 4 s ... up to 30 s), each time
  with one line (which child, exit code, restart count); the learner comes back with ``--resume``, the router on
  its port. A child whose restart budget is spent, or that exits with a user error (code 2: bad flags, config or
  data; restarting cannot help), ends the run with one line naming it, its own error line and its log.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent (saavn up) dies, however it dies."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _prepare_child(nice: int, cpus: tuple[int, ...] = ()) -> None:
    _die_with_parent()
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError:  # a CPU outside this container's set: run unpinned rather than not at all
            pass


class ClusterError(Exception):
    """A child failed for good (one line naming it and its log)."""


@dataclass
class Child:
    name: str
    cmd: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    metrics_port: int = 0
    nice: int = 0
    cpus: tuple[int, ...] = ()
    """CPUs this child is pinned to (empty: any)."""
    restarts: int = 0
    """times this child was restarted after a crash."""
    restart_cmd: list[str] | None = None
    """command line of a restart (the learner's has --resume); None = cmd."""
    retry_at: float = 0.0
    """monotonic time of the scheduled restart (0 = none scheduled)."""
    done: bool = field(default=False)
    """exited 0 where that means finished (the learner at --steps): not restarted."""
    pump: threading.Thread | None = None
    """copies the child's output into its rotating log."""

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def last_error_line(log_path: Path) -> str:
    """The child's own ``error: ...`` line (what a user mistake prints), else its last line."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    errs = [ln for ln in lines if ln.startswith("error:")]
    return errs[-1] if errs else (lines[-1] if lines else "")


class RotatingLog:
    """A child's log, rolled by size: ``name.log`` then ``name.log.1`` ... ``name.log.<backups>`` (the oldest is
    dropped), so a week-long run's logs stay bounded. Appends across restarts of the child."""

    def __init__(self, path: Path, max_bytes: int = 50 << 20, backups: int = 3) -> None:
        self.path, self.max_bytes, self.backups = Path(path), max_bytes, backups
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fh = open(self.path, "ab")
        self.size = self.fh.tell()
        self._lock = threading.Lock()

    def _rotate(self) -> None:
        self.fh.close()
        for i in range(self.backups - 1, 0, -1):
            older = self.path.with_name(f"{self.path.name}.{i}")
            if older.exists():
                os.replace(older, self.path.with_name(f"{self.path.name}.{i + 1}"))
        if self.backups:
            os.replace(self.path, self.path.with_name(f"{self.path.name}.1"))
        else:
            self.path.unlink(missing_ok=True)
        self.fh, self.size = open(self.path, "ab"), 0

    def write(self, data: bytes) -> None:
        with self._lock:
            if self.size and self.size + len(data) > self.max_bytes:
                self._rotate()
            self.fh.write(data)
            self.fh.flush()
            self.size += len(data)

    def pump(self, stream) -> threading.Thread:
        """Copy a child's output (a pipe) into this log from a daemon thread until the child closes it."""
        def run() -> None:
            for line in iter(stream.readline, b""):
                self.write(line)
            stream.close()
        t = threading.Thread(target=run, name=f"log-{self.path.name}", daemon=True)
        t.start()
        return t

    def close(self) -> None:
        with self._lock:
            self.fh.close()


class Supervisor:
    """Owns the children: ``spawn``, ``poll`` (restarts, fatal failures) and ``stop``."""

    def __init__(self, budget: int = 5, backoff_s: float = 1.0, on_change: Callable[[], None] | None = None,
                 say: Callable[[str], None] | None = None, log_max_bytes: int = 50 << 20,
                 log_backups: int = 3) -> None:
        self.children: dict[str, Child] = {}
        self.logs: dict[str, RotatingLog] = {}
        self.log_max_bytes, self.log_backups = log_max_bytes, log_backups
        self.budget, self.backoff_s = budget, backoff_s
        self.pgid: int | None = None
        self.on_change = on_change or (lambda: None)
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))

    def add(self, child: Child) -> Child:
        self.children[child.name] = child
        return child

    def __getitem__(self, name: str) -> Child:
        return self.children[name]

    def spawn(self, c: Child, cmd: list[str] | None = None) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
        # the children run `python -m services.<role>`: the same `services` package as this one, from any cwd
        repo = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (repo, env.get("PYTHONPATH", "")) if p)
        if c.name not in self.logs:
            self.logs[c.name] = RotatingLog(c.log_path, self.log_max_bytes, self.log_backups)
        c.proc = subprocess.Popen(cmd or c.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env=env, process_group=self.pgid or 0,
                                  preexec_fn=lambda: _prepare_child(c.nice, c.cpus))
        c.pump = self.logs[c.name].pump(c.proc.stdout)
        if self.pgid is None:
            self.pgid = c.proc.pid

    def poll(self, finished_ok: tuple[str, ...] = ()) -> None:
        """Restart crashed children (after their backoff); ClusterError when one fails for good. A child in
        ``finished_ok`` that exits 0 is marked done instead."""
        now = time.monotonic()
        for c in self.children.values():
            if c.proc is None or c.done or c.alive:
                continue
            rc = c.proc.returncode
            if c.pump is not None:
                c.pump.join(timeout=2.0)  # its last lines (the error line) are in the log before we read it
            if rc == 0 and c.name in finished_ok:
                c.done = True
                continue
            if c.retry_at == 0.0:
                if rc == 2 or c.restarts >= self.budget:
                    why = "a user error" if rc == 2 else f"restart budget of {self.budget} spent"
                    err = last_error_line(c.log_path)
                    raise ClusterError(f"{c.name} exited with code {rc} ({why})" + (f": {err}" if err else "")
                                       + f" (see {c.log_path})")
                delay = min(30.0, self.backoff_s * 2 ** c.restarts)
                c.retry_at = now + delay
                self.say(f"saavn up: {c.name} exited with code {rc}; restart {c.restarts + 1}/{self.budget} "
                         f"in {delay:.0f} s (log {c.log_path})")
            elif now >= c.retry_at:
                c.retry_at = 0.0
                c.restarts += 1
                self.spawn(c, c.restart_cmd)
                self.on_change()

    def stop(self, timeout_s: float = 45.0, last: tuple[str, ...] = ("router",)) -> None:
        """SIGTERM every service (the learner checkpoints), then the ``last`` ones; SIGKILL whatever is left."""
        kids = list(self.children.values())
        for group in ([c for c in kids if c.name not in last], [c for c in kids if c.name in last]):
            for c in group:
                if c.alive:
                    c.proc.send_signal(signal.SIGTERM)
            end = time.monotonic() + timeout_s
            for c in group:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=max(0.1, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say(f"saavn up: {c.name} did not stop within {timeout_s:.0f} s: killing it")
                    c.proc.kill()
                    c.proc.wait()
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)  # grandchildren (e.g. data workers) of any service
            except (ProcessLookupError, PermissionError):
                pass
        for c in kids:
            if c.pump is not None:
                c.pump.join(timeout=2.0)
        for lg in self.logs.values():
            lg.close()
