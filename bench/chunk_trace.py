"""Which files one trajectory chunk really crosses, measured on a running ``saavn up`` (docs/architecture.md).

A profiler hook (``sys.setprofile`` on every thread, zenoh's callback threads included) is put into the learner and
the sim worker through a ``sitecustomize`` on their PYTHONPATH. It records the source file of every Python function
called *beneath* the chunk path's entry points:

* worker: ``RolloutActor.rollout`` (a chunk's steps), ``RolloutStorage.chunk``, ``ChunkPublisher.put``,
  ``SimWorker._on_weights`` and ``SimWorker._swap_weights`` (the new weights coming back);
* learner: ``ChunkIngest.on_payload`` / ``next_chunk`` (intake, checks), ``Learner._update`` (batch, PPO) and
  ``Learner._publish`` (the weights going out).

Files of the project are listed; the simulator the rollout drives (``saavn_common/env``, ``saavn_common/data``) is
counted apart, as are side writes of an update (curve, recordings, metrics, TensorBoard) and third-party code.

    .venv/bin/python bench/chunk_trace.py [--steps 3072]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

ROOTS = {
    "worker": [("saavn_common/rl/actor.py", "rollout"), ("saavn_common/rl/trajectory.py", "chunk"),
               ("saavn_common/bus/channels.py", "put"), ("services/sim_worker/worker.py", "_on_weights"),
               ("services/sim_worker/worker.py", "_swap_weights")],
    "learner": [("services/learner/learner.py", "on_payload"), ("services/learner/learner.py", "next_chunk"),
                ("services/learner/learner.py", "_update"), ("services/learner/learner.py", "_publish")],
}
SIMULATOR = ("saavn_common/env/", "saavn_common/data/", "saavn_common/cache.py")   # cache: the env's RIR/spectra LRU
PROJECT = ("saavn_common/", "services/")
SIDE_WRITES = ("saavn_common/rl/curve.py", "saavn_common/tensorboard_log.py", "saavn_common/plots.py",
               "saavn_common/bus/recording.py", "saavn_common/telemetry.py", "saavn_common/atomic.py",
               "saavn_common/ratelimit.py")

# Installed into the traced process: no imports of the project, nothing printed.
HOOK = r'''
import json, os, sys, threading, atexit
_argv = " ".join(getattr(sys, "orig_argv", sys.argv))
_role = "learner" if "services.learner" in _argv else "worker" if "services.sim_worker" in _argv else None
if _role and os.environ.get("SAAVN_TRACE_DIR"):
    _roots = {tuple(r) for r in json.loads(os.environ["SAAVN_TRACE_ROOTS"])[_role]}
    _repo = os.environ["SAAVN_TRACE_REPO"] + "/"
    _is_root, _seen, _lock = {}, set(), threading.Lock()

    def _root(code):
        r = _is_root.get(code)
        if r is None:
            f = code.co_filename
            r = f.startswith(_repo) and (f[len(_repo):], code.co_name) in _roots
            _is_root[code] = r
        return r

    def _prof(frame, event, arg):
        if event != "call":
            return
        f = frame.f_code.co_filename
        if not f.startswith(_repo) or f in _seen:
            return
        fr = frame
        while fr is not None:
            if _root(fr.f_code):
                with _lock:
                    _seen.add(f)
                return
            fr = fr.f_back

    def _dump():
        path = os.path.join(os.environ["SAAVN_TRACE_DIR"], f"{_role}-{os.getpid()}.json")
        with _lock:
            data = sorted(s[len(_repo):] for s in _seen)
        with open(path + ".tmp", "w") as fh:
            json.dump(data, fh)
        os.replace(path + ".tmp", path)

    def _every():
        import time
        while True:
            time.sleep(2)
            _dump()
    # zenoh runs subscriber callbacks on its own (Rust) threads, which threading.setprofile never sees: the
    # callback wrapper of channels.py turns the hook on in each of them
    import importlib.abc, importlib.machinery

    class _PatchChannels(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name != "saavn_common.bus.channels":
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            run = spec.loader.exec_module

            def exec_module(module):
                run(module)
                orig = module._raw

                def _raw(callback):
                    inner = orig(callback)

                    def on_sample(sample):
                        if sys.getprofile() is None:
                            sys.setprofile(_prof)
                        return inner(sample)
                    return on_sample
                module._raw = _raw
            spec.loader.exec_module = exec_module
            return spec
    sys.meta_path.insert(0, _PatchChannels())
    threading.setprofile(_prof)
    sys.setprofile(_prof)
    threading.Thread(target=_every, daemon=True).start()
    atexit.register(_dump)
'''


def trace(steps: int, work: Path) -> dict[str, list[str]]:
    hook = work / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    out = work / "trace"
    out.mkdir()
    env = dict(os.environ, PYTHONPATH=f"{hook}{os.pathsep}{ROOT}", SAAVN_TRACE_DIR=str(out),
               SAAVN_TRACE_ROOTS=json.dumps(ROOTS), SAAVN_TRACE_REPO=str(ROOT), SAAVN_TENSORBOARD="1")
    cmd = [sys.executable, "-m", "services.app.cli", "up", "--preset", "tiny", "--workers", "1", "--steps", str(steps),
           "--out", str(work / "run"), "--no-final-eval", "--eval-every", "100000", "--data-root",
           str(ROOT / "data" / "tiny"), "--make-data"]
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        raise SystemExit(f"chunk_trace: saavn up failed ({res.returncode}):\n{res.stderr[-3000:]}")
    got: dict[str, set[str]] = {"worker": set(), "learner": set()}
    for f in out.glob("*.json"):
        got[f.name.split("-", 1)[0]].update(json.loads(f.read_text()))
    return {k: sorted(v) for k, v in got.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3072, help="steps of the traced run (a few updates)")
    ap.add_argument("--json", default=None, help="also write the result here")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="saavn-trace-") as tmp:
        got = trace(a.steps, Path(tmp))
    files = sorted(f for f in set(got["worker"]) | set(got["learner"]) if f.startswith(PROJECT))
    sim = [f for f in files if f.startswith(SIMULATOR)]
    side = [f for f in files if f in SIDE_WRITES]
    path = [f for f in files if f not in sim and f not in side]
    print(f"chunk path (rollout -> learner update -> weights back): {len(path)} files")
    for f in path:
        where = "+".join(k for k in ("worker", "learner") if f in got[k])
        print(f"  {f}  ({where})")
    print(f"side writes of an update: {len(side)} files: {', '.join(side)}")
    print(f"the simulator the rollout drives: {len(sim)} files under {' and '.join(SIMULATOR)}")
    if a.json:
        Path(a.json).write_text(json.dumps({"path": path, "side_writes": side, "simulator": sim, "by_role": got},
                                           indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
