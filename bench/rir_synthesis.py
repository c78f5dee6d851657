"""RIR synthesis on an mp3d-like house: where the time of one source goes, before (acoustics v2: pyroomacoustics ISM,
2000 rays, -60 dB, float32) and after (the mp3d-like fast path: numpy ISM, the same 2000-ray tail with the
ray-tracing room kept per scene, -45 dB / 0.375 s cap, µ-law files), and how the RIRs change on a few pairs.

    .venv/bin/python bench/rir_synthesis.py [--sources 5] [--pairs 8]

Per stage (median over sources): image sources, ray tracing (+ its room), tail noise, trim, file encoding.
RIR changes per (receiver, source) pair, fast vs v2 (median and worst over pairs and headings): total energy (dB),
direct-path level (dB, the 2 ms around the direct arrival), early decay time EDT and T20 from the Schroeder curve
(ms), interaural time difference (cross-correlation lag of the first 5 ms after arrival, samples) and level
difference (dB); and the log1p spectrogram change of a real clip through the RIR (µ-law included).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pyroomacoustics as pra

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine_info import describe  # noqa: E402

from saavn_common.data import rirfile  # noqa: E402
from saavn_common.data.generate import acoustics, soundbank  # noqa: E402
from saavn_common.data.generate.floorplan import generate_floorplan  # noqa: E402
from saavn_common.data.generate.presets import PRESETS, Y_OFFSET  # noqa: E402
from saavn_common.data.generate.writer import rir_bytes  # noqa: E402
from saavn_common.env.audio import convolve_truncated, spectrogram  # noqa: E402

V2 = {"ism": "pra", "rt_rays": 2000, "tail_db": -60.0, "max_rir_s": 0.0, "rir_format": "f32"}
# (v2's RIRs = what acoustics v2 wrote for every preset before the fast path; tiny still writes exactly these)


def params_of(preset, **over) -> dict:
    d = {"sample_rate": preset.sample_rate, "ism_order": preset.ism_order, "late_seed": 0, "ism": preset.ism,
         "rt_rays": preset.rt_rays, "tail_db": preset.tail_db, "max_rir_s": preset.max_rir_s,
         "rir_format": preset.rir_format}
    d.update(over)
    return d


def stages(plan, source: int, params: dict) -> dict[str, float]:
    """Seconds per stage of one batch as a worker makes it (batch_from_params' own timings), plus encoding."""
    timings: dict[str, float] = {}
    t, c = time.perf_counter(), time.process_time()
    batch = acoustics.batch_from_params(plan, source, params, timings=timings)
    t_batch = time.perf_counter() - t
    timings["_cpu"] = time.process_time() - c
    t = time.perf_counter()
    nbytes = [len(rir_bytes(r, params["sample_rate"], params["rir_format"])) for r in batch.values()]
    timings["encode files"] = time.perf_counter() - t
    timings["total"] = t_batch + timings["encode files"]
    timings["_bytes"] = float(np.mean(nbytes))
    timings["_disk"] = float(np.mean(np.ceil(np.asarray(nbytes) / 4096) * 4096))
    return timings


def _arrival(plan, rcv: int, src: int, sr: int) -> int:
    d = float(np.linalg.norm(plan.nodes[rcv] - plan.nodes[src]))
    return int(round(d / pra.constants.get("c") * sr)) + pra.constants.get("frac_delay_length") // 2


def _decay_ms(x: np.ndarray, sr: int, lo: float, hi: float) -> float:
    """Time for the Schroeder curve to fall from lo to hi dB, extrapolated to 60 dB (EDT: 0/-10, T20: -5/-25)."""
    e = np.sum(x.astype(np.float64) ** 2, axis=1)
    sch = np.cumsum(e[::-1])[::-1]
    if sch[0] <= 0:
        return float("nan")
    db = 10 * np.log10(np.maximum(sch / sch[0], 1e-30))
    i0, i1 = np.argmax(db <= lo), np.argmax(db <= hi)
    if i1 <= i0:
        return float("nan")
    return float((i1 - i0) / sr * 1e3 * 60.0 / (lo - hi))


def compare(plan, pairs, v2: dict, fast: dict, sr: int, sound: np.ndarray, ulaw: bool = True) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {k: [] for k in ("energy dB", "direct dB", "EDT ms", "T20 ms", "ITD smp",
                                                    "ILD dB", "spec max", "spec mean")}
    by_src: dict[int, tuple[dict, dict]] = {}
    for rcv, src in pairs:
        if src not in by_src:
            by_src[src] = (acoustics.batch_from_params(plan, src, v2), acoustics.batch_from_params(plan, src, fast))
        a_batch, b_batch = by_src[src]
        for az in (0, 90):
            a = a_batch[(rcv, az)]
            b = b_batch[(rcv, az)]
            if ulaw:
                b = rirfile.ulaw_decode(*rirfile.ulaw_encode(b))
            if not np.any(a) or not np.any(b):
                continue
            n0 = _arrival(plan, rcv, src, sr)
            en = lambda x: float(np.sum(x.astype(np.float64) ** 2))  # noqa: E731
            rows["energy dB"].append(10 * np.log10(en(b) / en(a)))
            w = slice(max(0, n0 - 16), n0 + 17)
            if en(a[w]) > 0 and en(b[w]) > 0:
                rows["direct dB"].append(10 * np.log10(en(b[w]) / en(a[w])))
            rows["EDT ms"].append(_decay_ms(b, sr, 0, -10) - _decay_ms(a, sr, 0, -10))
            rows["T20 ms"].append(_decay_ms(b, sr, -5, -25) - _decay_ms(a, sr, -5, -25))
            e = slice(max(0, n0 - 16), n0 + int(0.005 * sr))

            def itd(x):
                seg = x[e].astype(np.float64)
                if len(seg) < 4:
                    return 0
                c = np.correlate(seg[:, 0], seg[:, 1], mode="full")
                return int(np.argmax(c)) - (len(seg) - 1)

            def ild(x):
                s = np.sum(x[e].astype(np.float64) ** 2, axis=0)
                return 10 * np.log10(max(s[1], 1e-30) / max(s[0], 1e-30))

            if plan.segment_free(plan.nodes[rcv], plan.nodes[src]) and rcv != src:   # a direct path to lateralise
                rows["ITD smp"].append(itd(b) - itd(a))
                rows["ILD dB"].append(ild(b) - ild(a))
            sa = spectrogram(convolve_truncated(sound, a, sr))
            sb = spectrogram(convolve_truncated(sound, b, sr))
            rows["spec max"].append(float(np.abs(sa - sb).max()))
            rows["spec mean"].append(float(np.abs(sa - sb).mean()))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sources", type=int, default=5, help="sources timed per model (median reported)")
    ap.add_argument("--pairs", type=int, default=8, help="(receiver, source) pairs compared")
    args = ap.parse_args()
    print(describe())
    p = PRESETS["mp3d-like"]
    plan = generate_floorplan("bench", p, np.random.default_rng([0, 0, 1]), Y_OFFSET[p.dataset])
    n = len(plan.nodes)
    rng = np.random.default_rng(0)
    sources = [int(s) for s in rng.choice(n, args.sources, replace=False)]
    v2, fast = params_of(p, **V2), params_of(p)
    print(f"mp3d-like house: {n} nodes, {len(plan.rooms)} rooms, {len(plan.polygon)} walls, ISM order "
          f"{p.ism_order}; sources {sources}")
    acoustics.batch_from_params(plan, sources[0], fast)   # the kept ray-tracing room, as a worker has it
    res = {}
    for name, prm in (("before (v2)", v2), ("after (fast)", fast)):
        runs = [stages(plan, s, prm) for s in sources]
        res[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(f"{'stage (median s/source)':28s} {'before (v2)':>12s} {'after (fast)':>13s}")
    for k in res["before (v2)"]:
        if k.startswith("_"):
            continue
        print(f"{k:28s} {res['before (v2)'][k]:12.2f} {res['after (fast)'][k]:13.2f}")
    b, a = res["before (v2)"], res["after (fast)"]
    print(f"{'CPU seconds (synthesis)':28s} {b['_cpu']:12.2f} {a['_cpu']:13.2f}")
    print(f"speed-up per source: {b['total'] / a['total']:.1f}x wall, {b['_cpu'] / a['_cpu']:.1f}x CPU")
    files = 3_005_860   # 4 n^2 summed over the 12 mp3d-like scenes of seed 0 (2977 nodes)
    for name, r in res.items():
        print(f"{name}: mean file {r['_bytes'] / 1e3:.1f} kB ({r['_disk'] / 1e3:.1f} kB on 4 kB blocks) -> "
              f"~{r['_disk'] * files / 1e9:.0f} GB RIRs for a full mp3d-like tree; full-tree synthesis "
              f"~{r['total'] * 2977 / 2 / 60:.0f} min on 2 workers at this load, "
              f"~{r['_cpu'] * 2977 / 2 / 60:.0f} min of CPU / 2 cores")
    clip = soundbank.synthesize("telephone", "telephone", 0)
    from scipy.signal import resample_poly

    sound = resample_poly(clip, p.sample_rate, soundbank.SR).astype(np.float32)[:p.sample_rate]
    pairs = [(int(r), int(s)) for r, s in zip(rng.choice(n, args.pairs), rng.choice(sources, args.pairs))]
    pairs += [(s, s) for s in sources[:2]]   # standing on the source
    for s_ in sources:   # and in sight of it, 2-5 m away (direct path: ITD/ILD)
        los = [r for r in range(n) if 2.0 <= np.linalg.norm(plan.nodes[r] - plan.nodes[s_]) <= 5.0
               and plan.segment_free(plan.nodes[r], plan.nodes[s_])]
        pairs += [(int(r), s_) for r in rng.choice(los, min(2, len(los)), replace=False)]
    cases = [("fast, µ-law files, vs v2", fast, True), ("fast, before µ-law, vs v2", fast, False),
             ("reference: v2 with another tail-noise seed, vs v2", {**v2, "late_seed": 1}, False)]
    for title, prm, ulaw in cases:
        rows = compare(plan, pairs, v2, prm, p.sample_rate, sound, ulaw)
        print(f"{title} ({len(pairs)} pairs x 2 headings): median / worst change")
        for k, v in rows.items():
            v = np.asarray([x for x in v if np.isfinite(x)])
            if len(v):
                print(f"  {k:10s} median {np.median(v):+8.3f}   worst {v[np.argmax(np.abs(v))]:+8.3f}   (n={len(v)})")


if __name__ == "__main__":
    main()
