"""A small process exposing every service's telemetry, fed by real wire traffic (for the Prometheus scrape test).

    python tests/telemetry_feed.py PORTS_JSON [SECONDS]

Serves learner/sim_worker/evaluator/router metrics on free loopback ports (written to PORTS_JSON), then loops:
encodes a chunk, decodes it against the spec (every 4th one corrupted, so rejections are counted by reason), and
records the worker/learner/evaluator quantities the services record.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from saavn_common.env.metrics import REGISTRY  # noqa: E402
from saavn_common.atomic import atomic_write_text  # noqa: E402
from saavn_common.telemetry import EvaluatorMetrics, LearnerMetrics, RouterMetrics, WorkerMetrics  # noqa: E402
from saavn_common.bus.wire import TrajectoryChunk, WireError, decode, encode  # noqa: E402
from test_wire import make_chunk, make_spec  # noqa: E402


def main(ports_file: str, seconds: float = 60.0) -> None:
    lm, wm, em, rm = (LearnerMetrics("feed", "learner"), WorkerMetrics("feed", "w-0"),
                      EvaluatorMetrics("feed", "evaluator"), RouterMetrics("feed", "router"))
    ports = {m.ROLE: m.serve(0, "127.0.0.1") for m in (lm, wm, em, rm)}
    atomic_write_text(ports_file, json.dumps(ports))
    spec = make_spec(T=8)
    rng = np.random.default_rng(0)
    version, i, end = 0, 0, time.monotonic() + seconds
    rm.transports.set(3)
    lm.workers_alive.set(1)
    lm.workers_expected.set(1)
    lm.record_disk_free(Path(ports_file).parent)
    lm.checkpoint_time.set(time.time())
    while time.monotonic() < end:
        t0 = time.perf_counter()
        chunk = make_chunk(spec, B=2, seed=i)
        chunk.policy_version = max(0, version - int(rng.integers(0, 3)))
        wm.env_step.observe(0.002)
        wm.inference.observe(0.001)
        data = encode(chunk)
        if i % 4 == 3:
            data = data[:-7]  # truncated on the wire -> "malformed"
        wm.publish.observe(time.perf_counter() - t0)
        wm.chunks_sent.inc()
        wm.sent_bytes.inc(len(data))
        wm.steps_sampled.inc(chunk.steps)
        lm.chunks_received.inc()
        try:
            got = decode(data, TrajectoryChunk, spec=spec, run_id="run1")
        except WireError as exc:
            lm.chunks_rejected.labels(reason=exc.reason).inc()
        else:
            lm.steps_received.inc(got.steps)
            lag = version - got.policy_version
            lm.policy_lag.observe(lag)
            if lag > 1:
                lm.stale_chunks.labels(action="dropped").inc()
            lm.queue_depth.set(i % 3)
            lm.record_train_episodes(got.episodes)
        if i % 5 == 4:
            version += 1
            stats = {"agent": float(got.arrays["rewards"].mean()), "attacker": -float(got.arrays["rewards"].mean())}
            lm.record_update(time.perf_counter() - t0, spec.T * 2 * 4, version,
                             losses={p: {"policy": v, "value": v * v, "entropy": 1.0, "total": v} for p, v in stats.items()},
                             approx_kl={"agent": 0.01, "attacker": 0.02}, clip_fraction={"agent": 0.1, "attacker": 0.2},
                             entropy={h: 1.0 for h in ("agent", "pos", "vol", "cat")})
            wm.weights_version.set(version)
            wm.weight_loads.inc()
            wm.weight_latency.observe(0.005)
            for env in ("clean", "P_random"):
                em.record_result(env, "val_telephone", version, 4,  # every exported metric of the registry
                                 {**{m.key: 0.5 for m in REGISTRY if m.prometheus}, "spl": 0.1 * (version % 10),
                                  "success": 0.5, "r_mean": 1.0}, 0.05)
        i += 1
        time.sleep(0.05)
    for m in (lm, wm, em, rm):
        m.close()


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 60.0)
