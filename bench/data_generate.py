"""Time `make_dataset("tiny")` (median of a few runs into temp dirs) and its size on disk; estimate the per-scene
cost of the large presets from one floor plan each (one source simulated, scaled by the node count).

    .venv/bin/python bench/data_generate.py [--runs 3] [--estimate]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from saavn_common.data.generate import acoustics, render
from saavn_common.data.generate.floorplan import generate_floorplan
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import PRESETS, Y_OFFSET
from saavn_common.data.generate.writer import rir_bytes


def _du(path: Path) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def bench_tiny(runs: int) -> None:
    times, sizes = [], []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            man = make_dataset("tiny", Path(tmp) / "tiny", seed=0, progress=False)
            times.append(time.perf_counter() - t)
            sizes.append(_du(Path(tmp) / "tiny"))
    c = man["counts"]
    print(f"tiny: {len(man['complete_scenes'])} scenes, {c['nodes']} nodes, {c['rir_files']} RIR files")
    print(f"tiny: median {statistics.median(times):.1f} s over {runs} runs (min {min(times):.1f}, max {max(times):.1f}); "
          f"{statistics.median(sizes) / 1e6:.0f} MB on disk")


def estimate(name: str) -> None:
    p = PRESETS[name]
    plan = generate_floorplan("bench", p, np.random.default_rng([0, 0, 1]), Y_OFFSET[p.dataset])
    n = len(plan.nodes)
    params = {"sample_rate": p.sample_rate, "ism_order": p.ism_order, "late_seed": 0, "ism": p.ism,
              "rt_rays": p.rt_rays, "tail_db": p.tail_db, "max_rir_s": p.max_rir_s}
    acoustics.batch_from_params(plan, 0, params)   # a worker keeps the scene's ray-tracing room (fast path)
    t = time.perf_counter()
    batch = acoustics.batch_from_params(plan, n // 2, params)
    t_src = time.perf_counter() - t
    per_file = np.mean([-(-len(rir_bytes(r, p.sample_rate, p.rir_format)) // 4096) * 4096 for r in batch.values()])
    t = time.perf_counter()
    render.render_all(plan, range(n), (0, 90, 180, 270), p.obs_size)
    t_obs = time.perf_counter() - t
    workers = min(2, os.cpu_count() or 1)
    print(f"{name}: {n} nodes, {len(plan.rooms)} rooms, {len(plan.polygon)} walls; one source {t_src:.1f} s "
          f"-> full RIRs ~{t_src * n / workers / 60:.0f} min/scene on {workers} cores, "
          f"~{per_file * 4 * n * n / 1e9:.1f} GB/scene ({per_file / 1e3:.0f} kB/file on 4 kB blocks, {p.rir_format}); "
          f"renders {t_obs:.1f} s/scene; "
          f"lazy: one first-use source batch ~{t_src:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--estimate", action="store_true", help="also estimate replica-like and mp3d-like per scene")
    args = ap.parse_args()
    print(f"machine: {platform.platform()}, python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}")
    bench_tiny(args.runs)
    if args.estimate:
        for name in ("replica-like", "mp3d-like"):
            estimate(name)


if __name__ == "__main__":
    main()
