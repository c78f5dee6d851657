"""Environment step throughput on one core: agent + one attacker with all heads random, depth on.

Reports env steps/s and the ratio (env step time) / (time of one STFT magnitude of 1 s of stereo audio at the
dataset's rate), both measured in this run on this machine (target: median ratio <= 2 at 44.1 kHz, <= 3 at
16 kHz), the audio cache's hit rate, and the memory (RSS) of a 16-env VectorEnv in a fresh process.  An env step
is a VectorEnv step of ``--num-envs`` B envs divided by B.

With ``--baseline`` the old code path (one env rendered at a time, RIR spectra by rfft: ``render_batch=0``, no
index) is timed beside the new ones in the same process, in interleaved blocks of ``--block`` steps (the machine
is shared and noisy): ``batched`` (``render_batch`` = B envs per FFT pass) and, when the tree has one (``--rir-index``
builds it), ``batched+index`` (RIR spectra memory-mapped from ``saavn env rir-index``).  All paths play the same
seeded episodes and actions; their observations are bit-identical.

    .venv/bin/python bench/env_step.py --data-root data/replica-like --dataset replica
    .venv/bin/python bench/env_step.py --preset replica-like      # generates the tree first (saavn data make)
    .venv/bin/python bench/env_step.py --preset replica-small     # one small 44.1 kHz house, real loader (~1 min)
    .venv/bin/python bench/env_step.py --synthetic-rir-s 0.23     # in-memory stand-in (its rir() synthesises)
    .venv/bin/python bench/env_step.py --preset replica-small --preset-dir /tmp --baseline --rir-index --num-envs 4
"""

from __future__ import annotations

import os

# one core: no BLAS/FFT thread pools (scipy.fft is called with workers=1 anyway)
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/: machine_info

PRESET_DATASET = {"tiny": "mp3d", "mp3d-like": "mp3d", "replica-like": "replica", "replica-small": "replica"}


def replica_small():
    """The replica-like preset (44.1 kHz, 0.5 m grid, 128 px, same acoustics) cut to one small house of ~35 nodes,
    so its full RIR set (~0.6 GB) is generated in about a minute on 2 cores and the bench times the real loader."""
    from saavn_common.data.generate.presets import get_preset

    return get_preset("replica-like").with_(
        name="replica-small", num_scenes=1, house_cells=((6, 7), (5, 6)), min_room_cells=3, max_room_cells=5,
        scene_splits=(0, 0, 0), episodes={"train_telephone": 40, "val_telephone": 8, "test_telephone": 40,
                                          "train_multiple": 40, "val_multiple": 8, "test_multiple_unheard": 8})


def pin_one_core() -> str:
    try:
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to cpu {cpu}"
    except (AttributeError, OSError):
        return "not pinned"


def rss_mb() -> tuple[float, float]:
    """(current RSS, peak RSS) in MiB from /proc/self/status."""
    vals = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":", 1)
                vals[k] = int(v.split()[0]) / 1024
    return vals.get("VmRSS", float("nan")), vals.get("VmHWM", float("nan"))


def synthetic_source(sr: int, rir_seconds: float, side: int = 10, num_sounds: int = 102):
    """In-memory replica-like world for timing when a full 44.1 kHz tree is not at hand: a side×side 0.5 m grid,
    decaying binaural noise RIRs of ``rir_seconds`` (the generator's replica-like RIRs are ~0.23 s), 128×128
    depth, ``num_sounds`` 1 s clips.  RIRs are memoised (as the loader's LRU would) after a first synthesis."""
    import functools

    import networkx as nx

    from saavn_common.data import Episode, Scene, SoundBank
    from saavn_common.data.layout import quaternion_from_theta
    from saavn_common.env.sim import EnvSource

    g = nx.grid_2d_graph(side, side)
    g = nx.convert_node_labels_to_integers(g, label_attribute="rc")
    for n, a in g.nodes(data=True):
        a["point"] = (a["rc"][1] * 0.5, 0.0, a["rc"][0] * 0.5)
        del a["rc"]
    n_taps = int(sr * rir_seconds)
    decay = np.exp(-np.arange(n_taps) / (0.05 * sr))[:, None].astype(np.float32)

    @functools.lru_cache(maxsize=None)
    def rir(r: int, s: int, az: int) -> np.ndarray:
        x = np.random.default_rng(r * 7919 + s * 104729 + az).standard_normal((n_taps, 2)).astype(np.float32)
        return x * decay * 0.05

    depth = {}

    def obs(node: int, theta: int) -> dict:
        if (node, theta) not in depth:
            depth[(node, theta)] = {"depth": np.random.default_rng(node * 4 + theta).random((128, 128, 1),
                                                                                            np.float32)}
        return depth[(node, theta)]

    scene = Scene.from_graph("synthetic", g, 0.5, rir_fn=rir, obs_fn=obs)
    t = np.arange(44100) / 44100
    bank = SoundBank.from_waveforms({f"sound_{i:03d}": (44100, np.sin(2 * np.pi * (80 + 37 * i) * t)
                                                        .astype(np.float32)) for i in range(num_sounds)})
    eps = []
    for i in range(20):
        a, b = (i * 37) % (side * side), (i * 61 + 50) % (side * side)
        if scene.geodesic_steps(a, b) < 4:
            continue
        eps.append(Episode(str(i), "synthetic", tuple(scene.positions[a]), tuple(quaternion_from_theta(90 * (i % 4))),
                           tuple(scene.positions[b]), bank.names[i], scene.geodesic_distance(a, b), -1, {}))
    return EnvSource.from_scenes([scene], bank, sr, eps)


PATHS = {"baseline": (0, False), "batched": (None, False), "batched+index": (None, None)}
"""name → (render_batch: 0 = per env, None = B; rir_index: False = off, None = the tree's index)"""


def make_env(root: str, dataset: str, split: str, num_envs: int, seed: int, cache_mb: int,
             synthetic_rir_s: float = 0.0, path: str = "batched+index"):
    from saavn_common.data import SoundSpacesData
    from saavn_common.env import AttackerConfig, EnvConfig, VectorEnv

    rb, idx = PATHS[path]
    cfg = EnvConfig(depth=True, num_attackers=1, audio_cache_mb=cache_mb, render_batch=num_envs if rb is None else rb,
                    attacker=AttackerConfig(pos="random", vol="random", cat="random"))
    if synthetic_rir_s > 0:
        return VectorEnv(synthetic_source(44100, synthetic_rir_s), None, num_envs=num_envs, cfg=cfg, seed=seed)
    data = SoundSpacesData(root, dataset)
    return VectorEnv(data, split, num_envs=num_envs, cfg=cfg, seed=seed, rir_index=idx)


def stft_reference(sr: int, reps: int = 300) -> tuple[float, float]:
    """Median seconds of |STFT| (n_fft 512, hop 160, win 400) of 1 s of stereo audio, and of the full observation."""
    from saavn_common.env import audio

    x = np.random.default_rng(0).standard_normal((2, sr)).astype(np.float32)
    t_mag, t_obs = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        np.abs(audio.stft(x))
        t1 = time.perf_counter()
        audio.spectrogram(x)
        t2 = time.perf_counter()
        t_mag.append(t1 - t0)
        t_obs.append(t2 - t1)
    return float(np.median(t_mag)), float(np.median(t_obs))


def bench_steps(root: str, dataset: str, split: str, steps: int, warmup: int, seed: int, cache_mb: int,
                synthetic_rir_s: float = 0.0, paths: tuple[str, ...] = ("batched+index",), num_envs: int = 1,
                block: int = 100) -> dict:
    """Time each path's env steps in interleaved blocks (rotating which goes first), with the |STFT| reference
    taken between rounds; every path plays the same seeded actions."""
    from saavn_common.env.random_policy import RandomPolicy

    envs = {p: make_env(root, dataset, split, num_envs, seed, cache_mb, synthetic_rir_s, p) for p in paths}
    pols = {p: RandomPolicy(seed) for p in paths}
    sr = next(iter(envs.values())).source.sample_rate
    for p, env in envs.items():
        env.reset()
        for _ in range(warmup):
            env.step(pols[p].act(env.on_goal()))
    base = {p: (e.renderer.stats["hits"], e.renderer.stats["misses"]) for p, e in envs.items()}
    times = {p: [] for p in paths}
    episodes = dict.fromkeys(paths, 0)
    refs = [stft_reference(sr, 100)]
    rounds = -(-steps // block)
    for rnd in range(rounds):
        order = paths[rnd % len(paths):] + paths[: rnd % len(paths)]
        for p in order:
            env, pol = envs[p], pols[p]
            for _ in range(min(block, steps - rnd * block)):
                act = pol.act(env.on_goal())
                t0 = time.perf_counter()
                _, _, _, info = env.step(act)
                times[p].append((time.perf_counter() - t0) / num_envs)
                episodes[p] += len(info["episodes"])
        refs.append(stft_reference(sr, 50))
    ref = float(np.median([r[0] for r in refs]))
    env0 = next(iter(envs.values()))
    out = {"dataset": dataset, "split": split, "sample_rate": sr, "num_envs": num_envs,
           "spectrogram_shape": list(env0.obs_spec["spectrogram"][0]), "depth_shape": list(env0.obs_spec["depth"][0]),
           "steps_per_path": steps, "warmup": warmup, "block": block,
           "stft_mag_1s_stereo_ms": ref * 1e3,
           "stft_ref_range_ms": f"{min(r[0] for r in refs) * 1e3:.3f}-{max(r[0] for r in refs) * 1e3:.3f}",
           "full_observation_1s_stereo_ms": float(np.median([r[1] for r in refs])) * 1e3}
    for p in paths:
        t = np.asarray(times[p])
        r = envs[p].renderer
        hits, misses = r.stats["hits"] - base[p][0], r.stats["misses"] - base[p][1]
        idx = r.rir_index
        out[p] = {"env_step_median_ms": float(np.median(t)) * 1e3, "env_step_mean_ms": float(t.mean()) * 1e3,
                  "env_step_p90_ms": float(np.percentile(t, 90)) * 1e3, "env_steps_per_s": 1.0 / float(t.mean()),
                  "ratio_median_over_stft": float(np.median(t)) / ref, "ratio_mean_over_stft": float(t.mean()) / ref,
                  "episodes_finished": episodes[p], "audio_cache_hit_rate": hits / max(1, hits + misses),
                  "audio_cache_mb": r.cache_bytes / 2**20,
                  "rir_index": "off" if idx is None else f"hits {idx.stats['hits']} filled {idx.stats['filled']}"}
    if "baseline" in paths:
        b = out["baseline"]
        for p in paths:
            if p != "baseline":
                out[p]["median_vs_baseline"] = out[p]["env_step_median_ms"] / b["env_step_median_ms"]
                out[p]["mean_vs_baseline"] = out[p]["env_step_mean_ms"] / b["env_step_mean_ms"]
    return out


def precision_check(root: str, dataset: str, n: int, seed: int = 0) -> dict:
    """Max |float32 renderer − float64 recomputation| of the log spectrogram over ``n`` random two-source mixtures."""
    from saavn_common.data import SoundSpacesData
    from saavn_common.env.audio import AudioRenderer, Source
    from saavn_common.env.reference import observation_f64

    d = SoundSpacesData(root, dataset)
    rng = np.random.default_rng(seed)
    r = AudioRenderer(d.scene, d.sounds, d.sample_rate)
    worst, per = 0.0, []
    for _ in range(n):
        name = d.scene_names[int(rng.integers(len(d.scene_names)))]
        nodes = d.scene(name).nodes
        a, b, c = (int(x) for x in rng.choice(nodes, 3))
        az = int(rng.integers(4)) * 90
        srcs = [Source(name, a, c, az, int(rng.integers(len(d.sounds))), 1.0),
                Source(name, b, c, az, int(rng.integers(len(d.sounds))), float(rng.integers(1, 11)) / 10)]
        dev = float(np.abs(r.render(srcs) - observation_f64(srcs, d.scene, d.sounds, d.sample_rate)).max())
        per.append(dev)
        worst = max(worst, dev)
    return {"mixtures": n, "max_abs_dev_log_spec": worst, "median_of_max_abs_dev": float(np.median(per))}


def bench_rss(root: str, dataset: str, split: str, steps: int, seed: int, cache_mb: int,
              synthetic_rir_s: float = 0.0, path: str = "batched+index") -> dict:
    before, _ = rss_mb()
    env = make_env(root, dataset, split, 16, seed, cache_mb, synthetic_rir_s, path)
    from saavn_common.env.random_policy import RandomPolicy

    policy = RandomPolicy(seed)
    env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(policy.act(env.on_goal()))
    dt = time.perf_counter() - t0
    now, peak = rss_mb()
    return {"path": path, "num_envs": 16, "steps": steps, "rss_before_env_mb": before, "rss_mb": now, "peak_rss_mb": peak,
            "audio_cache_mb": env.renderer.cache_bytes / 2**20, "audio_cache_bound_mb": cache_mb,
            "vector_steps_per_s": 16 * steps / dt}


def ensure_preset(preset: str, out: Path) -> tuple[str, str]:
    dataset = PRESET_DATASET[preset]
    if preset == "replica-small":
        import json as _json

        from saavn_common.data.generate.make import make_dataset

        man = out / "manifest.json"
        if not man.is_file() or _json.loads(man.read_text()).get("status") != "complete":
            make_dataset(replica_small(), out, workers=2)
        return str(out), dataset
    if not (out / "metadata" / dataset).is_dir():
        saavn = Path(sys.executable).with_name("saavn")
        subprocess.run([str(saavn), "data", "make", "--preset", preset, "--out", str(out)], check=True)
    return str(out), dataset


def parse_args() -> argparse.Namespace:
    """The command line, with ``--preset`` / ``--synthetic-rir-s`` resolved into data root, dataset and split."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root")
    ap.add_argument("--dataset")
    ap.add_argument("--preset", choices=sorted(PRESET_DATASET), help="generate (if missing) and use this preset")
    ap.add_argument("--preset-dir", default="data", help="where presets are generated (<dir>/<preset>)")
    ap.add_argument("--split", default="test_telephone")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--rss-steps", type=int, default=200)
    ap.add_argument("--cache-mb", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-rss", action="store_true")
    ap.add_argument("--synthetic-rir-s", type=float, default=0.0,
                    help="time an in-memory 44.1 kHz replica-like world with RIRs of this length instead of a tree")
    ap.add_argument("--num-envs", type=int, default=1, help="B envs in the timed VectorEnv (step time is per env)")
    ap.add_argument("--baseline", action="store_true",
                    help="also time the old path (per-env rendering, no index) and the batched one without index")
    ap.add_argument("--rir-index", action="store_true",
                    help="build the tree's RIR spectra index if missing (saavn env rir-index) and time with it")
    ap.add_argument("--block", type=int, default=100, help="steps per interleaved block")
    ap.add_argument("--precision", type=int, default=0, metavar="N",
                    help="also report the float32 path's max deviation from float64 over N random mixtures")
    ap.add_argument("--rss-only", action="store_true", help=argparse.SUPPRESS)  # the child process
    ap.add_argument("--rss-path", default="batched+index", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.preset:
        args.data_root, args.dataset = ensure_preset(args.preset, Path(args.preset_dir) / args.preset)
    if args.synthetic_rir_s > 0:
        args.data_root, args.dataset, args.split = "(in-memory)", "replica", "synthetic"
    if not args.data_root or not args.dataset:
        ap.error("give --data-root and --dataset, or --preset, or --synthetic-rir-s")
    return args


def ensure_rir_index(data_root: str, dataset: str) -> dict:
    """Build the tree's RIR spectra index unless it exists; report its build time and size (or where it was)."""
    from saavn_common.data import SoundSpacesData
    from saavn_common.env import rir_index

    if rir_index.index_dir(data_root, dataset).is_dir():
        return {"prebuilt": str(rir_index.index_dir(data_root, dataset))}
    t0 = time.perf_counter()
    reps = rir_index.build(SoundSpacesData(data_root, dataset))
    return {"build_s": time.perf_counter() - t0, "scenes": len(reps),
            "disk_mb_per_scene": float(np.mean([r["disk_bytes"] for r in reps])) / 2**20}


def rss_in_child(args: argparse.Namespace, path: str) -> dict:
    """:func:`bench_rss` of ``path`` in a fresh process, so the number is the vector env's own footprint."""
    child = subprocess.run([sys.executable, __file__, "--data-root", args.data_root, "--dataset",
                            args.dataset, "--split", args.split, "--rss-steps", str(args.rss_steps),
                            "--cache-mb", str(args.cache_mb), "--seed", str(args.seed), "--synthetic-rir-s",
                            str(args.synthetic_rir_s), "--rss-only", "--rss-path", path],
                           check=True, capture_output=True, text=True)
    return json.loads(child.stdout.strip().splitlines()[-1])


def print_report(res: dict) -> None:
    """One ``key value`` line per result, nested dicts indented under their key."""
    for k, v in res.items():
        if isinstance(v, dict):
            print(f"{k}:")
            for kk, vv in v.items():
                print(f"  {kk:<32}{vv:.3f}" if isinstance(vv, float) else f"  {kk:<32}{vv}")
        else:
            print(f"{k:<34}{v:.3f}" if isinstance(v, float) else f"{k:<34}{v}")


def main() -> int:
    args = parse_args()
    pinned = pin_one_core()
    if args.rss_only:
        print(json.dumps(bench_rss(args.data_root, args.dataset, args.split, args.rss_steps, args.seed,
                                   args.cache_mb, args.synthetic_rir_s, args.rss_path)))
        return 0
    from machine_info import describe

    idx_report = None
    if args.rir_index and args.synthetic_rir_s <= 0:
        idx_report = ensure_rir_index(args.data_root, args.dataset)
    has_index = idx_report is not None
    paths = ("baseline", "batched") if args.baseline else ()
    paths += ("batched+index",) if has_index else (() if args.baseline else ("batched",))
    res = {"machine": describe(), "numpy": np.__version__, "cpu": pinned, "paths": ", ".join(paths)}
    if idx_report:
        res["rir_index"] = idx_report
    res.update(bench_steps(args.data_root, args.dataset, args.split, args.steps, args.warmup, args.seed,
                           args.cache_mb, args.synthetic_rir_s, paths, args.num_envs, args.block))
    if args.precision > 0 and args.synthetic_rir_s <= 0:
        res["precision_f32_vs_f64"] = precision_check(args.data_root, args.dataset, args.precision, args.seed)
    if not args.no_rss:
        for p in paths:
            res[f"rss_16_envs_{p}"] = rss_in_child(args, p)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_report(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
