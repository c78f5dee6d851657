"""The hostile-tester probes of issue 22, run against the tree this file is in (or ``--tree``): prints one line per
probe with what was measured. Used for docs/faults.md's before/now rows (a checkout of the earlier commit for
"before"); the regression tests are tests/test_faults_{progress,lives,soak}.py and tests/test_up_preflight.py.

    python bench/fault_probes.py --data-root DIR [--tree CHECKOUT] [--probes learner,lives,usererr]

* ``learner``: `saavn up` (avn, 2 workers x 2 envs, T=16, dist.ckpt_every 20): kill -9 the learner at v14, then
  the evaluator mid-run; where the restarted learner started, and whether `saavn up` ends after "final
  evaluation..." (bounded wait);
* ``lives``: router + learner + worker w0: a peer with the worker certificate sends one chunk as w0 with
  seq 2**62; the learner's progress in the next 60 s; then w0 kill -9'd and restarted with the same --id;
* ``usererr``: `saavn up` with an unknown --set key, a malformed --config, an unknown variant, --out under a file:
  exit code, stderr lines, seconds, files written.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETS = ["ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Tree:
    def __init__(self, root: Path, data: Path) -> None:
        self.root, self.data = root, data
        self.env = dict(os.environ, PYTHONPATH=str(root), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")

    def popen(self, args: list[str], log: Path) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, *args], cwd=self.root, env=self.env, stdout=open(log, "w"),
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def text(p: Path) -> str:
    return p.read_text(errors="replace") if p.exists() else ""


def version(log: Path) -> int:
    vs = [int(v) for v in re.findall(r" v(\d+) step ", text(log))]
    return max(vs) if vs else -1


def wait(cond, timeout_s: float, poll: float = 0.3) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll)
    return False


def pid(run: Path, name: str) -> int:
    return next(c["pid"] for c in json.loads((run / "cluster.json").read_text())["children"] if c["name"] == name)


def probe_learner(t: Tree, tmp: Path) -> None:
    run = tmp / "run"
    cmd = ["-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--workers", "2", "--steps", "2400",
           "--out", str(run), "--data-root", str(t.data), "--num-envs", "2", "--device", "cpu", "--eval-every", "3",
           "--eval-episodes", "2"]
    for s in SETS:
        cmd += ["--set", s]
    up = t.popen(cmd, tmp / "up.log")
    learner = run / "logs" / "learner.log"
    try:
        wait(lambda: version(learner) >= 14, 300)
        os.kill(pid(run, "learner"), signal.SIGKILL)
        t_kill = time.monotonic()
        wait(lambda: re.search(r"resumed .*step \d+|no checkpoint in .* starting a new run", text(learner)), 120)
        m = re.search(r"resumed .*step (\d+)|no checkpoint in .* starting a new run", text(learner))
        steps_before = 64 * 14
        print(f"learner kill -9 at v14 ({steps_before} steps): restarted: {m.group(0) if m else '?'} "
              f"({time.monotonic() - t_kill:.0f} s after the kill)", flush=True)
        wait(lambda: "evaluating v" in text(run / "logs" / "evaluator.log"), 300)
        os.kill(pid(run, "evaluator"), signal.SIGKILL)
        wait(lambda: "final evaluation on" in text(tmp / "up.log") or up.poll() is not None, 600)
        t_final = time.monotonic()
        done = wait(lambda: up.poll() is not None, 240, 1.0)
        table = (run / "eval" / "table.md").is_file()
        print(f"evaluator kill -9 mid-run: `saavn up` after 'final evaluation...': "
              + (f"exited rc {up.returncode} after {time.monotonic() - t_final:.0f} s" if done else
                 f"still waiting after {time.monotonic() - t_final:.0f} s (eval/table.md written: {table})"),
              flush=True)
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
            try:
                up.wait(60)
            except subprocess.TimeoutExpired:
                up.kill()


FORGER = r'''
import sys
from saavn_common.service import service_main
from services.sim_worker.options import WorkerOptions
from services.sim_worker.worker import SimWorker

class Forger(SimWorker):
    def setup(self):
        ok = super().setup()
        put = self.publisher.put
        def forged(chunk):
            chunk.seq = 2 ** 62
            return put(chunk)
        self.publisher.put = forged
        return ok

sys.exit(service_main(WorkerOptions, Forger, sys.argv[1:], prog="forger", doc="forger", role="sim_worker"))
'''


def duplicates(port: int) -> str:
    import urllib.request
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            m = re.search(r'saavn_learner_stale_chunks_total\{action="duplicate"[^}]*\} (\S+)', r.read().decode())
        return str(int(float(m.group(1)))) if m else "?"
    except OSError:
        return "?"


def lives_cluster(t: Tree, tmp: Path, fault: str) -> None:
    """router + learner + workers w0, w1 (2 chunks per update, as `saavn up --workers 2`); 60 s of versions
    before and after ``fault`` (forged: one chunk as w0 with seq 2**62; restart: w0 kill -9 + the same --id)."""
    ep, mport = f"tcp/127.0.0.1:{free_port()}", free_port()
    common = ["--connect", ep, "--run-id", "probe", "--data-root", str(t.data), "--no-shm"]
    learner_cmd = ["-m", "services.learner", *common, "--out", str(tmp / "run"), "--variant", "avn", "--preset",
                   "tiny", "--steps", "10000000", "--num-envs", "2", "--device", "cpu", "--metrics-port", str(mport),
                   "--set", "dist.chunks_per_update=2", *[x for s in SETS for x in ("--set", s)]]
    worker_cmd = ["-m", "services.sim_worker", *common, "--id", "w0", "--device", "cpu"]
    other_cmd = ["-m", "services.sim_worker", *common, "--id", "w1", "--device", "cpu"]
    (tmp / "forger.py").write_text(FORGER)
    ll = tmp / "learner.log"
    procs = [t.popen(["-m", "saavn_common.bus.router", "--listen", ep, "--no-shm"], tmp / "router.log")]
    try:
        time.sleep(3)
        procs.append(t.popen(learner_cmd, ll))
        procs.append(t.popen(worker_cmd, tmp / "w0.log"))
        procs.append(t.popen(other_cmd, tmp / "w1.log"))
        wait(lambda: version(ll) >= 5, 180)
        v = version(ll)
        time.sleep(60)
        base = version(ll) - v
        if fault == "forged":
            for p in procs[2:4]:  # held, so the forged chunk meets the learner's own version (not dropped as stale)
                p.send_signal(signal.SIGSTOP)
            f = t.popen([str(tmp / "forger.py"), *common, "--id", "w0", "--device", "cpu", "--max-chunks", "1"],
                        tmp / "forger.log")
            f.wait(180)
            for p in procs[2:4]:
                p.send_signal(signal.SIGCONT)
            what = "one chunk as w0 with seq 2**62 (worker certificate)"
        else:
            procs[2].send_signal(signal.SIGKILL)
            procs[2].wait(10)
            procs.append(t.popen(worker_cmd, tmp / "w0b.log"))
            what = "w0 kill -9, restarted with the same --id"
        v = version(ll)
        time.sleep(60)
        print(f"{what}: learner {base} versions in the 60 s before, {version(ll) - v} in the 60 s after; "
              f"duplicate chunks {duplicates(mport)}", flush=True)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()


def probe_lives(t: Tree, tmp: Path) -> None:
    for fault in ("forged", "restart"):
        (tmp / fault).mkdir()
        lives_cluster(t, tmp / fault, fault)


def probe_usererr(t: Tree, tmp: Path) -> None:
    (tmp / "FILE").write_text("x")
    (tmp / "bad.yaml").write_text("ppo: [unclosed\n")
    cases = {"unknown --set key": ["--set", "ppo.no_such_key=1"], "malformed --config": ["--config",
             str(tmp / "bad.yaml")], "unknown variant": ["--variant", "saavn:XYZ"], "--out FILE/run": []}
    for name, extra in cases.items():
        out = tmp / "FILE" / "run" if name == "--out FILE/run" else tmp / f"run-{len(extra)}-{abs(hash(name))}"
        cmd = ["-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--workers", "1", "--steps",
               "100", "--out", str(out), "--data-root", str(t.data), "--device", "cpu", *extra]
        t0 = time.monotonic()
        p = subprocess.run([sys.executable, *cmd], cwd=t.root, env=t.env, capture_output=True, text=True,
                           timeout=300)
        err = [x for x in p.stderr.splitlines() if x.strip()]
        written = sorted(x.name for x in out.iterdir()) if out.is_dir() else []
        print(f"{name}: rc {p.returncode}, {time.monotonic() - t0:.1f} s, {len(err)} stderr line(s), traceback "
              f"{'yes' if any('Traceback' in x for x in err) else 'no'}, last: {err[-1][:110] if err else ''!r}; "
              f"files written: {written}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True, type=Path)
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--probes", default="learner,lives,usererr")
    a = ap.parse_args()
    t = Tree(a.tree.resolve(), a.data_root.resolve())
    with tempfile.TemporaryDirectory(prefix="probe-certs-") as certs:  # mTLS + ACL, as a deployment runs
        subprocess.run([sys.executable, "-m", "services.app.cli", "certs", "--out", f"{certs}/c"], cwd=t.root,
                       env=t.env, check=True, capture_output=True)
        t.env.update(SAAVN_CERTS=f"{certs}/c")
        t.env.pop("SAAVN_INSECURE", None)
        run_probes(t, a.probes.split(","))


def run_probes(t: Tree, names: list[str]) -> None:
    for name in names:
        with tempfile.TemporaryDirectory(prefix=f"probe-{name}-") as d:
            {"learner": probe_learner, "lives": probe_lives, "usererr": probe_usererr}[name](t, Path(d))


if __name__ == "__main__":
    main()
