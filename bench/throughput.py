"""Distributed-system speeds on this machine (the distributed-services issue's 'Must show'):

    .venv/bin/python bench/throughput.py [--data-root data/tiny] [--preset paper] [--workers 2] [--num-envs 4]
        [--steps 14400] [--cluster-runs 3] [--publishers 8] [--subscribers 4] [--only cluster,ingest,broadcast]

(1) end-to-end env steps/s of the embedded cluster (``saavn up``: router + learner + W sim workers + evaluator
    as processes) with default-size nets (preset ``paper`` = appendix G sizes), from the learner's heartbeats:
    trained steps between the first and the last update seen (the start-up and first update are excluded);
(2) the learner-only ceiling, measured in the same run: ``bench/learner_step.py``'s PPO update on a synthetic batch
    of the cluster's shape (T = ppo.num_steps, B = workers x envs per worker, same nets, same torch threads as the
    learner service), and the ratio (1)/(2) (target >= 0.8);
(3) learner ingest capacity: ``bench/bus.py``'s measurement -- P publisher processes replay a tiny-preset chunk
    through a real router, the receiver decodes + validates each against the ChunkSpec off the zenoh thread ->
    env steps/s absorbed (target >= 20 000);
(4) weight broadcast latency: default-size agent + attacker weights published to S subscriber processes that each
    decode (template-checked) and load them into their own networks; latency = last 'loaded' minus publish time
    (same host clock), median of 10 (target <= 100 ms).

Prints the machine (platform, CPU count, load average before/after) and medians.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/: machine_info
from machine_info import describe  # noqa: E402


def _bench_module(name: str):
    """The sibling bench scripts as modules (reused, not copied)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def machine() -> str:
    return describe()


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f}"


# --------------------------------------------------------------------------------------------- (1) + (2)

def run_watching_learner(cluster) -> tuple[int, float, list[tuple[float, int]]]:
    """Run ``cluster`` to the end while sampling the learner's heartbeats (what `saavn up` shows) every 0.25 s:
    (exit code, wall seconds, [(time, trained steps)] in time order)."""
    seen: list[tuple[float, int]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.25):
            watch = cluster.watch  # the cluster's BusWatch, made once the bus is up
            if watch is None:
                continue
            with watch._lock:
                for t, s in watch.samples:
                    if not seen or t > seen[-1][0]:
                        seen.append((t, s))

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.monotonic()
    rc = cluster.run()
    done.set()
    th.join()
    return rc, time.monotonic() - t0, seen


def update_boundaries(seen: list[tuple[float, int]]) -> list[tuple[float, int]]:
    """The first heartbeat showing each new, non-zero trained-step count (one per learner update)."""
    changes: list[tuple[float, int]] = []
    for t, s in seen:
        if not changes or s != changes[-1][1]:
            changes.append((t, s))
    return [c for c in changes if c[1] > 0]


def bench_cluster(args: argparse.Namespace) -> None:
    import torch

    from saavn_common.run_config import build_cluster_config

    from saavn_common.rl.config import ModelConfig

    cfg = build_cluster_config(args.preset, args.variant, args.steps, [], num_envs=args.num_envs)
    default_nets = cfg.model == ModelConfig()  # learner_step.py times the default-size nets
    nets = "default-size agent+attacker nets" if default_nets else "the preset's small nets"
    T, B = cfg.ppo.num_steps, args.workers * cfg.num_envs
    learner_step = _bench_module("learner_step")
    torch.set_num_threads(args.learner_threads)
    print(f"(2) learner-only ceiling ({args.learner_threads} torch thread(s), like the learner service):")
    ceiling = learner_step.run(torch.device("cpu"), "mp3d", T, B, args.reps, 102)

    ratios = {}
    for mode in args.modes.split(","):
        # several whole runs: one run's rate moves with this shared machine's load; the median of the runs is the
        # figure, min-max the spread
        rates = [r for rep in range(args.cluster_runs) if (r := cluster_run(args, mode, cfg, nets, T, B, rep))]
        if not rates:
            continue
        e2e = statistics.median(rates)
        print(f"    [{mode}] end-to-end over {len(rates)} run(s): median {e2e:,.0f} env steps/s "
              f"(spread {min(rates):,.0f}-{max(rates):,.0f})")
        if default_nets:
            ratios[mode] = e2e / ceiling
            print(f"    [{mode}] ratio end-to-end / learner-only = {e2e:,.0f} / {ceiling:,.0f} = {e2e / ceiling:.2f} "
                  f"(runs {', '.join(f'{r / ceiling:.2f}' for r in rates)}; target >= 0.8)")
    if not default_nets:
        print("    no ratio: the learner-only ceiling times default-size nets; run with --preset paper")
    elif ratios:
        print("    summary: " + ", ".join(f"{m} {r:.2f}" for m, r in ratios.items()) + f"  ({load()})")


# how `saavn up` paces and places its children in each measured mode (bench_cluster's --modes)
MODES = {"sync": ([], False),  # the default: one chunk per worker and version (lag 0)
         "sync-pinned": ([], True),
         "overlap": (["dist.worker_chunks_per_version=2", "dist.max_policy_lag=1"], False),  # sampling beside the update
         "overlap-pinned": (["dist.worker_chunks_per_version=2", "dist.max_policy_lag=1"], True),
         # sampling beside the update, every chunk a version old corrected (V-trace weights, rl/offpolicy.py)
         "vtrace": (["dist.worker_chunks_per_version=2", "dist.max_policy_lag=0", "dist.stale_chunks=vtrace"], False)}


def cluster_run(args: argparse.Namespace, mode: str, cfg, nets: str, T: int, B: int, rep: int = 0) -> float | None:
    """One `saavn up` in ``mode``: its steady-state env steps/s (between the first and last update seen)."""
    from services.app.cluster import Cluster, UpOptions

    if mode not in MODES:
        raise SystemExit(f"error: --modes: unknown mode {mode!r} (known: {', '.join(MODES)})")
    sets, pin = MODES[mode]
    out = Path(args.out) / f"{mode}-{rep}" if args.out else Path(tempfile.mkdtemp(prefix=f"saavn-throughput-{mode}-"))
    opts = UpOptions(out=out, preset=args.preset, variant=args.variant, workers=args.workers, steps=args.steps,
                     data_root=Path(args.data_root), num_envs=args.num_envs, eval_every=10 ** 6, eval_episodes=1,
                     final_eval=False, device="cpu", progress_every_s=10.0, actor_nice=args.actor_nice,
                     overrides=sets, pin_cpus=pin)
    rc, wall, seen = run_watching_learner(Cluster(opts))
    changes = update_boundaries(seen)
    print(f"(1) [{mode}] embedded cluster: preset {args.preset} ({nets}), {args.variant}, "
          f"{args.workers} workers x {cfg.num_envs} envs, T={T}, batch {T * B} steps/update, "
          f"{' '.join(sets) or 'default pacing'}{', pinned CPUs' if pin else ''}, exit code {rc}, "
          f"wall {wall:.0f} s, run dir {out}")
    if len(changes) < 3:
        print(f"    only {len(changes)} updates observed: raise --steps for a steady-state rate")
        return None
    (ta, sa), (tb, sb) = changes[0], changes[-1]
    e2e = (sb - sa) / (tb - ta)
    per_update = [(b[0] - a[0]) for a, b in zip(changes, changes[1:])]
    print(f"    end-to-end: {e2e:,.0f} env steps/s trained over {len(changes) - 1} updates "
          f"(median {statistics.median(per_update):.1f} s/update)")
    from saavn_common.rl.curve import read_curve

    rows = read_curve(out)
    if rows:
        print(f"    learner curve: {len(rows)} updates, last steps_per_s {rows[-1].get('steps_per_s', 0):,.0f}")
    return e2e


# --------------------------------------------------------------------------------------------- (3)

def bench_ingest(args: argparse.Namespace) -> None:
    from saavn_common.bus.session import free_port

    bus = _bench_module("bus")
    spec = bus.spec_for(150)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "saavn_common.bus.router", "--listen", endpoint, "--insecure"], cwd=ROOT,
                              stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        rates = [bus.bench_ingest(endpoint, spec, 4, args.publishers, args.seconds, True)
                 for _ in range(args.ingest_reps)]
    finally:
        router.terminate()
        router.wait(10)
    print(f"(3) ingest: median {statistics.median(rates):,.0f} env steps/s absorbed over {len(rates)} runs "
          f"({args.publishers} publishers; target >= 20 000)")


# --------------------------------------------------------------------------------------------- (4)

def default_nets():
    from saavn_common.rl.config import ModelConfig
    from saavn_common.rl.networks import AgentNet, AttackerPolicy

    bus = _bench_module("bus")
    cfg = ModelConfig()
    return AgentNet(bus.OBS, cfg), AttackerPolicy(bus.OBS, cfg, bus.HEADS, num_attackers=1)


def loader(endpoint: str) -> None:
    """Subscriber process: decode each version against its nets' template and load it; print when loaded."""
    import torch

    from saavn_common.bus.channels import RunBus
    from saavn_common.bus.session import BusConfig, open_session
    from saavn_common.rl.networks import load_arrays, template
    from saavn_common.bus.wire import Weights, decode

    torch.set_num_threads(1)
    agent, attacker = default_nets()
    tmpl = {"agent": template(agent), "attacker": template(attacker)}
    session = open_session(BusConfig(connect=[endpoint], insecure=True))
    bus = RunBus(session, "bench")
    lock = threading.Lock()

    def on_weights(_key: str, payload: bytes) -> None:
        with lock:
            w = decode(payload, Weights, run_id="bench", template=tmpl)
            load_arrays(agent, w.tensors["agent"])
            load_arrays(attacker, w.tensors["attacker"])
            print(f"LOADED {w.version} {time.time():.6f}", flush=True)

    bus.subscribe_weights(on_weights)
    print("READY", flush=True)
    sys.stdin.readline()
    bus.close()
    session.close()


def bench_broadcast(args: argparse.Namespace) -> None:
    from saavn_common.bus.channels import RunBus
    from saavn_common.bus.session import BusConfig, free_port, open_session
    from saavn_common.rl.networks import module_arrays
    from saavn_common.bus.wire import Weights, encode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "saavn_common.bus.router", "--listen", endpoint, "--insecure"], cwd=ROOT,
                              stderr=subprocess.DEVNULL)
    subs: list[subprocess.Popen] = []
    try:
        time.sleep(1.0)
        agent, attacker = default_nets()
        tensors = {"agent": module_arrays(agent), "attacker": module_arrays(attacker)}
        session = open_session(BusConfig(connect=[endpoint], insecure=True))
        bus = RunBus(session, "bench")
        subs = [subprocess.Popen([sys.executable, __file__, "--role", "loader", "--endpoint", endpoint], cwd=ROOT,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                for _ in range(args.subscribers)]
        for s in subs:
            line = s.stdout.readline().strip()
            if line != "READY":
                raise RuntimeError(f"loader process failed to start: {line!r}")
        time.sleep(1.0)
        lat, size = [], 0
        for v in range(args.broadcasts + 1):
            data = encode(Weights(run_id="bench", version=v, tensors=tensors))
            size = len(data)
            t0 = time.time()
            bus.publish_weights(data)
            loaded = [float(s.stdout.readline().split()[2]) for s in subs]
            if v > 0:  # the first publish pays connection warm-up
                lat.append(max(loaded) - t0)
            time.sleep(0.3)
        bus.close()
        session.close()
        print(f"(4) broadcast: {size / 1e6:.1f} MB weights (default-size agent + attacker) to {len(subs)} "
              f"subscriber processes, publish -> all decoded + loaded into their nets: median "
              f"{statistics.median(lat) * 1e3:.1f} ms, max {max(lat) * 1e3:.1f} ms over {len(lat)} (target <= 100 ms)")
    finally:
        for s in subs:
            if s.stdin:
                s.stdin.close()
            try:
                s.wait(10)
            except subprocess.TimeoutExpired:
                s.kill()
        router.terminate()
        router.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", default="main", choices=["main", "loader"])
    ap.add_argument("--endpoint", default=None)
    ap.add_argument("--only", default="cluster,ingest,broadcast", help="comma list of cluster, ingest, broadcast")
    ap.add_argument("--data-root", default=str(ROOT / "data" / "tiny"),
                    help="data tree for the cluster (generated by saavn up when missing)")
    ap.add_argument("--preset", default="paper", help="paper = default-size nets (appendix G); tiny = small nets")
    ap.add_argument("--variant", default="saavn:PVC")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--actor-nice", type=int, default=10, help="niceness of workers/evaluator (saavn up's default)")
    ap.add_argument("--num-envs", type=int, default=4, help="environments per worker")
    ap.add_argument("--steps", type=int, default=14_400, help="cluster run length in env steps (default: 12 "
                    "updates of the paper preset's 2 x 4 x 150-step batch, 11 timed)")
    ap.add_argument("--cluster-runs", type=int, default=3, help="whole cluster runs per mode (median and spread)")
    ap.add_argument("--out", default=None, help="cluster run dirs go under it, one per mode (default: temp dirs)")
    ap.add_argument("--modes", default="sync", help="comma list of sync (the default pacing), sync-pinned, overlap "
                    "(2 chunks per worker and version: sampling beside the update, lag 1), overlap-pinned, vtrace (overlap "
                    "with every older chunk V-trace-corrected)")
    ap.add_argument("--learner-threads", type=int, default=1, help="torch threads of the learner-only ceiling")
    ap.add_argument("--reps", type=int, default=3, help="timed learner-only updates")
    ap.add_argument("--publishers", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=5.0, help="ingest run length")
    ap.add_argument("--ingest-reps", type=int, default=3)
    ap.add_argument("--subscribers", type=int, default=4)
    ap.add_argument("--broadcasts", type=int, default=10)
    args = ap.parse_args()
    if args.role == "loader":
        return loader(args.endpoint)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    print("machine:", machine())
    print("before:", load())
    if "cluster" in only:
        bench_cluster(args)
    if "ingest" in only:
        bench_ingest(args)
    if "broadcast" in only:
        bench_broadcast(args)
    print("after:", load())


if __name__ == "__main__":
    main()
