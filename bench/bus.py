"""Bus-level speeds: wire codec, learner-side ingest through a real router, weight broadcast latency.

    .venv/bin/python bench/bus.py [--T 150] [--B 4] [--publishers 4] [--seconds 5] [--subscribers 4] [--no-shm]
                                  [--tls] [--broadcast-only] [--reps 10]

(1) encode / decode+validate MB/s and steps/s of one tiny-preset chunk (depth 64x64x1, spectrogram 65x26x2);
(2) ingest: P publisher processes replay a pre-encoded chunk as fast as the bus takes it; this process receives
    them, queues the bytes off the zenoh callback and decodes + validates each against the ChunkSpec on a
    consumer thread (what the learner does before batching) -> env steps/s absorbed (target >= 20 000);
(2b) the same with the receiving process as the router (how the learner can embed it);
(3) broadcast: the default-size agent + attacker weights (AgentNet + AttackerPolicy, hidden 512) published to
    S subscriber processes that decode and load them into their nets like a sim worker; the shipped path beside
    the old one and each lever alone, interleaved (bench/broadcast.py); median of --reps (target <= 100 ms).
    ``--broadcast-only`` skips (1), (2), (2b).
Prints the machine and medians. Plain TCP by default; ``--tls`` runs (2), (3) and (2b) twice in one run, over plain
TCP and over mutual TLS with the router's access-control list (a fresh ``saavn certs`` set, each process with its
role's certificate: publishers sim_worker, ingest receiver and broadcaster learner, weight subscribers evaluator),
and prints the TLS/TCP ratios.
"""

from __future__ import annotations

import argparse
import logging
import queue
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/: machine_info
from machine_info import describe  # noqa: E402
import broadcast  # noqa: E402

from saavn_common.bus.channels import RunBus  # noqa: E402
from saavn_common.bus.session import BusConfig, free_port, open_session  # noqa: E402
from saavn_common.bus.wire import ChunkSpec, TrajectoryChunk, decode, encode  # noqa: E402

# the bus security of this run: ["--insecure"] or ["--certs", DIR]; passed to every process this bench starts
SEC: list[str] = ["--insecure"]


def bus_cfg(role: str, **kw) -> BusConfig:
    certs = SEC[1] if SEC[0] == "--certs" else None
    return BusConfig(role=role, certs=certs, insecure=certs is None, **kw)


def tls_on() -> bool:
    return SEC[0] == "--certs"


OBS = {"depth": ((64, 64, 1), np.float32), "spectrogram": ((65, 26, 2), np.float32)}
HEADS = {"pos": 4, "vol": 11, "cat": 102}


def machine() -> str:
    return describe()


def spec_for(T: int) -> ChunkSpec:
    return ChunkSpec(obs=OBS, T=T, hidden_size=512, num_attackers=1, head_sizes=tuple(HEADS.values()))


def make_chunk(spec: ChunkSpec, B: int, worker: str = "w-0", seq: int = 0) -> TrajectoryChunk:
    return TrajectoryChunk("bench", worker, seq, 0, *spec.example(B, seed=seq))


def bench_codec(spec: ChunkSpec, B: int, reps: int = 15) -> None:
    chunk = make_chunk(spec, B)
    data = encode(chunk)
    enc, dec = [], []
    for _ in range(reps):
        t = time.perf_counter()
        data = encode(chunk)
        enc.append(time.perf_counter() - t)
        t = time.perf_counter()
        decode(data, TrajectoryChunk, spec=spec)
        dec.append(time.perf_counter() - t)
    mb = len(data) / 1e6
    e, d = statistics.median(enc), statistics.median(dec)
    print(f"(1) codec: chunk T={spec.T} B={B} = {mb:.2f} MB | encode {e * 1e3:.2f} ms = {mb / e:.0f} MB/s "
          f"| decode+validate {d * 1e3:.2f} ms = {mb / d:.0f} MB/s = {chunk.steps / d:.0f} steps/s")


def publisher(endpoint: str, T: int, B: int, seconds: float, worker: str, shm: bool) -> None:
    session = open_session(bus_cfg("sim_worker", connect=[endpoint], shared_memory=shm))
    bus = RunBus(session, "bench")
    pub = bus.chunk_publisher(worker)
    data = encode(make_chunk(spec_for(T), B, worker))
    time.sleep(1.0)  # let the subscription propagate before timing starts on the receiver
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pub.put(data)
    bus.close()
    session.close()


def subscriber(endpoint: str, shm: bool) -> None:
    session = open_session(bus_cfg("evaluator", connect=[endpoint], shared_memory=shm))
    try:
        broadcast.subscriber(session, OBS, HEADS)
    finally:
        session.close()


def spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, *args, *SEC], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def bench_ingest(endpoint: str, spec: ChunkSpec, B: int, n_pub: int, seconds: float, shm: bool,
                 as_router: bool = False) -> float:
    """Print and return the env steps/s absorbed (decoded + validated) in the steady window."""
    # as_router: the receiving process is itself the router (one hop less for every chunk byte)
    cfg = (bus_cfg("router", mode="router", listen=[endpoint], shared_memory=shm) if as_router
           else bus_cfg("learner", connect=[endpoint], shared_memory=shm))
    session = open_session(cfg)
    bus = RunBus(session, "bench")
    q: queue.Queue = queue.Queue(maxsize=256)
    dropped = [0]
    times: list[float] = []
    steps = [0]
    stop = threading.Event()

    def on_chunk(_key: str, payload: bytes) -> None:
        try:
            q.put_nowait(payload)
        except queue.Full:  # never block zenoh's thread; count it like the learner does
            dropped[0] += 1

    def consume() -> None:
        while not stop.is_set():
            try:
                data = q.get(timeout=0.1)
            except queue.Empty:
                continue
            c = decode(data, TrajectoryChunk, spec=spec, run_id="bench")
            steps[0] += c.steps
            times.append(time.monotonic())

    th = threading.Thread(target=consume, daemon=True)
    th.start()
    bus.subscribe_chunks(on_chunk)
    extra = [] if shm else ["--no-shm"]
    pubs = [spawn(["--role", "publisher", "--endpoint", endpoint, "--T", str(spec.T), "--B", str(B),
                   "--seconds", str(seconds), "--worker", f"p{i}", *extra]) for i in range(n_pub)]
    for p in pubs:
        p.wait()
    time.sleep(0.5)
    stop.set()
    th.join()
    bus.close()
    session.close()
    if len(times) < 2:
        print("(2) ingest: no chunks arrived")
        return 0.0
    # steady window: skip the first 10% of arrivals (publishers start staggered)
    k = len(times) // 10
    window = times[-1] - times[k]
    rate = (len(times) - 1 - k) * spec.T * B / window if window > 0 else float("nan")
    mb = len(encode(make_chunk(spec, B))) / 1e6
    print(f"(2{'b' if as_router else ''}) ingest{' (receiver is the router)' if as_router else ''} "
          f"[{'mTLS+ACL' if tls_on() else 'TCP'}]: {n_pub} publishers, chunk {mb:.2f} MB, shm {'on' if shm else 'off'}: "
          f"{len(times)} chunks decoded+validated, {rate:.0f} steps/s absorbed ({rate / (spec.T * B) * mb:.0f} MB/s), "
          f"{dropped[0]} dropped at the queue (target >= 20000 steps/s)")
    return rate


def bench_broadcast(endpoint: str, n_sub: int, shm: bool, reps: int) -> float:
    """Print the per-mode table; return the shipped path's median publish -> all loaded (s)."""
    session = open_session(bus_cfg("learner", connect=[endpoint], shared_memory=shm))
    extra = [] if shm else ["--no-shm"]
    try:
        out = broadcast.bench_broadcast(session, lambda: spawn(["--role", "subscriber", "--endpoint", endpoint,
                                                                *extra]),
                                        n_sub, reps, OBS, HEADS,
                                        f"{'mTLS+ACL' if tls_on() else 'TCP'}, shm {'on' if shm else 'off'}")
    finally:
        session.close()
    return out["views"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", default="main", choices=["main", "publisher", "subscriber"])
    ap.add_argument("--endpoint", default=None)
    ap.add_argument("--T", type=int, default=150)
    ap.add_argument("--B", type=int, default=4)
    ap.add_argument("--publishers", type=int, default=4)
    ap.add_argument("--subscribers", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--worker", default="p0")
    ap.add_argument("--no-shm", dest="shm", action="store_false")
    ap.add_argument("--tls", action="store_true", help="also run (2), (3), (2b) over mTLS + ACL; print the ratios")
    ap.add_argument("--repeat", type=int, default=1, help="run (2), (3), (2b) this many times per mode (medians)")
    ap.add_argument("--reps", type=int, default=10, help="(3): broadcasts per path")
    ap.add_argument("--broadcast-only", action="store_true", help="run (3) only")
    ap.add_argument("--certs", default=None, help=argparse.SUPPRESS)  # child processes: the run's security
    ap.add_argument("--insecure", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    # the TCP baseline is insecure on purpose: keep its one warning line per process out of the results
    logging.getLogger("saavn_common.bus.session").setLevel(logging.ERROR)
    if args.certs:
        SEC[:] = ["--certs", args.certs]
    if args.role == "publisher":
        return publisher(args.endpoint, args.T, args.B, args.seconds, args.worker, args.shm)
    if args.role == "subscriber":
        return subscriber(args.endpoint, args.shm)
    print(machine())
    spec = spec_for(args.T)
    if not args.broadcast_only:
        bench_codec(spec, args.B)
    results: dict[str, list[tuple[float, float, float]]] = {}
    modes = [["--insecure"]]
    if args.tls:
        from saavn_common.bus.certs import make_certs
        modes.append(["--certs", str(make_certs(Path(tempfile.mkdtemp(prefix="saavn-bench-certs-"))))])
    for _ in range(args.repeat):  # interleaved, so that load drifting on a shared machine hits both alike
        for mode in modes:
            SEC[:] = mode
            results.setdefault("mTLS+ACL" if tls_on() else "TCP", []).append(bench_links(spec, args))
    if args.tls and args.broadcast_only:
        tb, sb = (statistics.median(r[1] for r in results[k]) for k in ("TCP", "mTLS+ACL"))
        print(f"broadcast, shipped path, all loaded: TCP {tb * 1e3:.1f} / mTLS {sb * 1e3:.1f} ms = {sb / tb:.2f}x")
    elif args.tls:
        (ti, tb, tr), (si, sb, sr) = ([statistics.median(col) for col in zip(*results[k])] for k in ("TCP", "mTLS+ACL"))
        print(f"medians of {args.repeat}: ingest TCP {ti:.0f} / mTLS {si:.0f} steps/s, broadcast TCP {tb * 1e3:.1f} / "
              f"mTLS {sb * 1e3:.1f} ms, ingest into the router TCP {tr:.0f} / mTLS {sr:.0f} steps/s")
        print(f"mTLS+ACL / TCP (same run): ingest {si / ti:.2f}x steps/s, broadcast {sb / tb:.2f}x latency, "
              f"ingest into the router {sr / tr:.2f}x steps/s")


def bench_links(spec: ChunkSpec, args: argparse.Namespace) -> tuple[float, float, float]:
    """(2), (3), (2b) under the current SEC: (ingest steps/s, broadcast median latency s, router-ingest steps/s)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "saavn_common.bus.router", "--listen", endpoint, *SEC,
                               *([] if args.shm else ["--no-shm"])], cwd=ROOT, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        ingest = (float("nan") if args.broadcast_only else
                  bench_ingest(endpoint, spec, args.B, args.publishers, args.seconds, args.shm))
        bcast = bench_broadcast(endpoint, args.subscribers, args.shm, args.reps)
    finally:
        router.terminate()
        router.wait(10)
    if args.broadcast_only:
        return ingest, bcast, float("nan")
    own = f"tcp/127.0.0.1:{free_port()}"
    return ingest, bcast, bench_ingest(own, spec, args.B, args.publishers, args.seconds, args.shm, as_router=True)


if __name__ == "__main__":
    main()
