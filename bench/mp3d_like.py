"""Env steps/s on a fresh lazy mp3d-like tree (all attacker heads random), over the first minute and at steady state.

A "fresh" tree is a hard-linked copy of a skeleton made once with ``saavn data make --preset mp3d-like --rirs lazy``
(metadata, observations, episodes; no RIRs), so every run starts with no RIR on disk.

    .venv/bin/python bench/mp3d_like.py --skeleton /tmp/mp3d_skel [--minutes 11] [--envs 8] [--mode after|before]

``after``: this code (background synthesis pool, goals/attackers only where RIRs exist, fast mp3d-like acoustics).
``before``: the same tree with the v2 acoustics parameters (pyroomacoustics ISM, 2000 rays, float32) and no pool:
every new source position blocks the step while its batch is simulated (the behaviour issue 15 measured).
Prints steps/s per 10 s window, the first-minute and last-minute rates, max/percentile step times, how many source
batches are on disk and how often an attacker move was held back for missing RIRs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine_info import describe  # noqa: E402

from saavn_common.data import SoundSpacesData  # noqa: E402
from saavn_common.env.config import AttackerConfig, EnvConfig  # noqa: E402
from saavn_common.env.sim import EnvSource  # noqa: E402
from saavn_common.env.vector import VectorEnv  # noqa: E402

V2_KEYS = ("ism", "tail_db", "max_rir_s", "rir_format")


def fresh_tree(skeleton: Path, out: Path, mode: str) -> Path:
    if out.exists():
        shutil.rmtree(out)
    subprocess.run(["cp", "-al", str(skeleton), str(out)], check=True)
    shutil.rmtree(out / "binaural_rirs", ignore_errors=True)
    if mode == "before":   # what a tree written before the fast path holds: v2 parameters in every floor plan
        for fp in (out / "metadata").glob("*/*/saavn_floorplan.json"):
            d = json.loads(fp.read_text())
            for k in V2_KEYS:
                d["acoustics"].pop(k, None)
            d["acoustics"]["rt_rays"] = 2000
            fp.unlink()   # a hard link: replace, never write through
            fp.write_text(json.dumps(d, indent=1))
    man_path = out / "manifest.json"
    man = json.loads(man_path.read_text())
    dsm = man["datasets"]["mp3d"]
    if mode == "before":
        dsm.pop("rir_synthesis", None)
        dsm.pop("rir_background", None)
    else:
        dsm["rir_background"] = True   # (skeletons made before the flag existed)
    man_path.unlink()
    man_path.write_text(json.dumps(man, indent=1))
    return out


def run(root: Path, mode: str, split: str, envs: int, seconds: float, seed: int) -> dict:
    data = SoundSpacesData(root, "mp3d")
    cfg = EnvConfig(num_attackers=1, attacker=AttackerConfig(pos="random", vol="random", cat="random"))
    t_start = time.perf_counter()
    if mode == "before":
        src = EnvSource.from_data(_NoPool(data), split)
    else:
        src = EnvSource.from_data(data, split)
    env = VectorEnv(src, None, num_envs=envs, cfg=cfg, seed=seed)
    env.reset()
    t_ready = time.perf_counter() - t_start
    rng = np.random.default_rng(seed)
    times: list[float] = []
    windows: list[tuple[float, int]] = []
    held = moves = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    w_start, w_steps, w_cpu = t0, 0, c0
    while True:
        before = [[a.node for a in s.attackers] for s in env.sims]
        a = time.perf_counter()
        _, _, done, info = env.step(rng.integers(1, 4, size=envs))
        b = time.perf_counter()
        times.append(b - a)
        m, h = _held_moves(env, before, done, info)
        moves, held = moves + m, held + h
        w_steps += envs
        if b - w_start >= 10.0:
            cpu = time.process_time()
            windows.append((round(b - t0, 1), round(w_steps / (b - w_start), 1), round(w_steps / max(1e-9, cpu - w_cpu), 1)))
            print(f"  t={b - t0:6.0f} s  {w_steps / (b - w_start):7.1f} env steps/s wall, "
                  f"{w_steps / max(1e-9, cpu - w_cpu):7.1f} per CPU-second of this process", flush=True)
            w_start, w_steps, w_cpu = b, 0, cpu
        if b - t0 >= seconds:
            break
    synth = data._synth
    lazy = data._synthesizer()
    batches = sum(lazy.batch_done(name, k) for name in data.scene_names for k in range(lazy.num_nodes(name)))
    def wall_rate(lo: float, hi: float) -> float:
        sel = [w for w in windows if lo < w[0] <= hi + 1]
        return round(statistics.mean(w[1] for w in sel), 1) if sel else float("nan")

    def cpu_rate(lo: float, hi: float) -> float:
        sel = [w for w in windows if lo < w[0] <= hi + 1]
        return round(statistics.mean(w[2] for w in sel), 1) if sel else float("nan")

    out = {"mode": mode, "envs": envs, "setup_s": round(t_ready, 1), "windows": windows,
           "first_minute_wall": wall_rate(0, 60), "last_minute_wall": wall_rate(seconds - 60, seconds),
           "first_minute_per_cpu_s": cpu_rate(0, 60), "last_minute_per_cpu_s": cpu_rate(seconds - 60, seconds),
           "load_avg_end": os.getloadavg()[0],
           "first_minute_in_steps": _rate(times, envs, 0, 60),
           "last_minute_in_steps": _rate(times, envs, seconds - 60, seconds),
           "step_ms_p50": 1e3 * statistics.median(times), "step_ms_p99": 1e3 * float(np.percentile(times, 99)),
           "step_ms_max": 1e3 * max(times), "slowest_step_at_s": float(np.cumsum(times)[int(np.argmax(times))]),
           "steps_over_100ms": int(np.sum(np.asarray(times) > 0.1)), "attacker_moves_held": held, "attacker_forward_moves": moves,
           "in_process_batches": getattr(synth, "computed_sources", 0) if synth else 0,
           "batches_on_disk": batches, "batches_total": sum(lazy.num_nodes(n) for n in data.scene_names)}
    data.close_rir_pool()
    return out


def _held_moves(env, before, done, info) -> tuple[int, int]:
    """(attacker forward moves with a neighbour ahead, of them held back for missing RIRs) in one step."""
    moves = held = 0
    for k, s in enumerate(env.sims):
        if done[k]:
            continue
        for i, att in enumerate(s.attackers):
            if info["attacker_applied"][k][i][0] == 1 and \
                    s.scene.neighbor_in_direction(before[k][i], (270 - att.theta) % 360) is not None:
                moves += 1
                held += att.node == before[k][i]
    return moves, held


class _NoPool:
    """The data object as the env saw it before: lazy, no pool, no readiness (every miss blocks the step)."""

    def __init__(self, data) -> None:
        self._d = data
        self.background_rirs = False

    def __getattr__(self, name):
        return getattr(self._d, name)


def _rate(times: list[float], envs: int, lo: float, hi: float) -> float:
    t = np.cumsum(times)
    sel = (t > lo) & (t <= hi)
    return float(sel.sum() * envs / max(1e-9, np.sum(np.asarray(times)[sel])))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skeleton", type=Path, required=True, help="a lazy mp3d-like tree made once (not modified)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/saavn_bench_mp3d"), help="where the fresh copy goes")
    ap.add_argument("--mode", choices=("after", "before"), default="after")
    ap.add_argument("--minutes", type=float, default=11.0)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--split", default="train_telephone")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true", help="keep the fresh tree afterwards")
    args = ap.parse_args()
    print(describe())
    root = fresh_tree(args.skeleton, args.work, args.mode)
    print(f"fresh lazy tree {root} ({args.mode}), split {args.split}, {args.envs} envs, 1 random attacker")
    res = run(root, args.mode, args.split, args.envs, args.minutes * 60.0, args.seed)
    print(json.dumps(res, indent=1))
    print(f"{args.mode}: first minute {res['first_minute_wall']:.1f} env steps/s wall "
          f"({res['first_minute_per_cpu_s']:.1f} per CPU-s), last minute {res['last_minute_wall']:.1f} wall "
          f"({res['last_minute_per_cpu_s']:.1f} per CPU-s), step p50 {res['step_ms_p50']:.1f} ms p99 {res['step_ms_p99']:.1f} ms max "
          f"{res['step_ms_max']:.0f} ms, attacker forward moves held {res['attacker_moves_held']}/"
          f"{res['attacker_forward_moves']}")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
