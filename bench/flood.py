"""A rogue-but-authenticated peer floods the chunk key with garbage: how much does the learner's update rate drop,
and how much does its log grow? (Issue 11: within 20 % of normal, log bounded.)

    python bench/flood.py --data-root data/tiny [--seconds 20]

Router, learner (AVN, tiny, one chunk per update) and one sim worker over mTLS + ACL with a throwaway CA; the update
rate is measured for --seconds, then again while a process holding a sim_worker certificate (the only role the
ACL lets put chunks) puts small garbage payloads on `chunks/flood` as fast as it can (at nice 10, so the two cores
are not simply taken from the learner). Prints both rates, their ratio, the messages the flooder sent, the
learner's rejected-chunk counter and its log growth, and the machine line.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.machine_info import describe  # noqa: E402

VERSION = re.compile(r" v(\d+) step ")
SETS = ["ppo.num_steps=16", "ppo.epochs=1", "env.max_steps=60", "dist.chunks_per_update=1", "dist.ckpt_every=100000"]


def flooder(endpoint: str, run_id: str, seconds: float) -> None:
    """Child process: garbage on the chunk key as a sim worker; prints how many messages it put."""
    from saavn_common.bus.channels import CHUNKS
    from saavn_common.bus.session import BusConfig, open_session

    session = open_session(BusConfig(connect=[endpoint], role="sim_worker"))
    pub = session.declare_publisher(CHUNKS.key_for(run_id, worker_id="flood"))
    n, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        pub.put(b"\x93garbage!" + n.to_bytes(4, "little"))
        n += 1
    session.close()
    print(f"SENT {n}", flush=True)


def _versions(log: Path) -> list[tuple[float, int]]:
    out = []
    for line in log.read_text(errors="replace").splitlines():
        m = VERSION.search(line)
        if m:
            out.append((time.mktime(time.strptime(line[:19], "%Y-%m-%d %H:%M:%S")), int(m.group(1))))
    return out


def _rate(log: Path, t0: float, t1: float) -> float:
    vs = [v for t, v in _versions(log) if t0 <= t <= t1]
    return (max(vs) - min(vs)) / (t1 - t0) if len(vs) >= 2 else 0.0


def _rejected(port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return sum(float(ln.rsplit(" ", 1)[1]) for ln in text.splitlines()
               if ln.startswith("saavn_learner_chunks_rejected_total{"))


def measure(data_root: Path, seconds: float, work: Path | None = None) -> dict:
    """Normal and flooded update rates, the flood's size, the learner's rejections and log growth."""
    from saavn_common.bus.certs import make_certs
    from saavn_common.bus.session import free_port

    work = work or Path(tempfile.mkdtemp(prefix="saavn-flood-"))
    env = dict(os.environ, SAAVN_CERTS=str(make_certs(work / "certs")), PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    env.pop("SAAVN_INSECURE", None)
    port, mport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--run-id", "flood", "--data-root", str(data_root)]
    log = work / "learner.log"
    procs = []

    def start(cmd: list[str], out=subprocess.DEVNULL, nice: int = 0) -> subprocess.Popen:
        procs.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                      preexec_fn=(lambda: os.nice(nice)) if nice else None))
        return procs[-1]
    try:
        start([sys.executable, "-m", "saavn_common.bus.router", "--listen", ep])
        time.sleep(2.0)
        learner = [sys.executable, "-m", "services.learner", *common, "--out", str(work / "run"), "--variant", "avn",
                   "--steps", "100000000", "--num-envs", "2", "--device", "cpu", "--metrics-port", str(mport)]
        for s in SETS:
            learner += ["--set", s]
        start(learner, out=open(log, "w"))
        start([sys.executable, "-m", "services.sim_worker", *common, "--id", "w0"])
        end = time.monotonic() + 240
        while len(_versions(log)) < 3:
            if time.monotonic() > end or procs[1].poll() is not None:
                raise RuntimeError("the learner did not start training:\n" + log.read_text()[-2000:])
            time.sleep(1.0)
        t0 = time.time()
        time.sleep(seconds)
        t1 = time.time()
        size0, rej0 = log.stat().st_size, _rejected(mport)
        fl = start([sys.executable, __file__, "--role", "flooder", "--endpoint", ep, "--seconds", str(seconds)],
                   out=subprocess.PIPE, nice=10)
        out = fl.communicate(timeout=seconds + 60)[0].decode()
        t2 = time.time()
        text = log.read_text(errors="replace")[size0:]
        return {"normal": _rate(log, t0, t1), "flooded": _rate(log, t1 + 1, t2),
                "sent": int(re.search(r"SENT (\d+)", out).group(1)) if "SENT" in out else 0,
                "rejected": _rejected(mport) - rej0, "log_growth": log.stat().st_size - size0,
                "warning_lines": sum(" WARNING " in ln for ln in text.splitlines())}
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, default=ROOT / "data/tiny")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--role", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "flooder":
        flooder(args.endpoint, "flood", args.seconds)
        return 0
    r = measure(args.data_root, args.seconds)
    print(describe())
    print(f"updates/s normal {r['normal']:.2f}, under a flood of {r['sent']:,} garbage messages in {args.seconds:.0f} s "
          f"{r['flooded']:.2f} (ratio {r['flooded'] / max(r['normal'], 1e-9):.2f}); learner rejected "
          f"{r['rejected']:,.0f}, its log grew {r['log_growth']:,} bytes ({r['warning_lines']} warning lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
