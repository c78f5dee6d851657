"""`saavn data make`: write a procedurally generated SoundSpaces 1.0 tree (resumable, with a manifest)."""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import platform
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ...atomic import atomic_write_bytes, atomic_write_text
from ...errors import UserError
from . import acoustics, episodes as ep, render, soundbank
from .floorplan import FloorPlan, generate_floorplan
from .presets import SPLITS, Y_OFFSET, Preset, get_preset
from .writer import gz_json, wav_bytes, write_metadata, write_observations, write_rirs

log = logging.getLogger(__name__)
MANIFEST = "manifest.json"
THETAS = (0, 90, 180, 270)


def _versions() -> dict:
    import networkx
    import pyroomacoustics
    import scipy

    try:
        from importlib.metadata import version
        saavn = version("saavn")
    except Exception:  # not installed (running from a checkout)
        saavn = "0+checkout"
    return {"saavn": saavn, "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "pyroomacoustics": pyroomacoustics.__version__, "networkx": networkx.__version__}


def _acoustic_params(p: Preset, seed: int) -> dict:
    return {"sample_rate": p.sample_rate, "ism_order": p.ism_order, "late_seed": seed, "rt_rays": acoustics.RT_RAYS}


# ---- per-source worker (forked; the plan is handed over once per scene) ---------------------------------------
_W: dict = {}


def _init_worker(plan_json: dict, root: str, dataset: str, sr: int, order: int, late_seed: int) -> None:
    _W.update(plan=FloorPlan.from_json(plan_json), root=Path(root), dataset=dataset, sr=sr, order=order,
              late_seed=late_seed)


def _source_job(source: int) -> int:
    rirs = acoustics.simulate_source(_W["plan"], source, _W["sr"], _W["order"], late_seed=_W["late_seed"])
    return write_rirs(_W["root"], _W["dataset"], _W["plan"].name, source, rirs, _W["sr"])


def compute_scene_rirs(plan_json: dict, root: Path, dataset: str, sr: int, order: int, late_seed: int,
                       workers: int, progress: bool) -> int:
    sources = list(range(len(plan_json["nodes"])))
    args = (plan_json, str(root), dataset, sr, order, late_seed)
    bar = tqdm(total=len(sources), desc=f"  rirs {plan_json['name']}", unit="src", disable=not progress,
               file=sys.stderr, leave=False)
    total = 0
    if workers > 1 and "fork" in mp.get_all_start_methods():
        with mp.get_context("fork").Pool(workers, initializer=_init_worker, initargs=args) as pool:
            for n in pool.imap_unordered(_source_job, sources):
                total += n
                bar.update()
    else:
        _init_worker(*args)
        for s in sources:
            total += _source_job(s)
            bar.update()
    bar.close()
    return total


# ---- the tree ----------------------------------------------------------------------------------------------
def _check_out(out: Path, preset: Preset, seed: int, rirs: str) -> dict | None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    man_path = out / MANIFEST
    if man_path.exists():
        try:
            man = json.loads(man_path.read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{man_path}: unreadable manifest ({exc}); remove the folder to regenerate") from None
        want = {"generator": "saavn", "preset": preset.name, "seed": seed}
        got = {k: man.get(k) for k in want}
        if got != want:
            raise UserError(f"{out} holds a different data set ({got}); choose another --out or remove it")
        if man.get("datasets", {}).get(preset.dataset, {}).get("rirs") != rirs:
            raise UserError(f"{out} was generated with --rirs {man['datasets'][preset.dataset].get('rirs')}; "
                            f"re-run with that or use another --out")
        return man
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"--out {out} is a non-empty folder without a saavn {MANIFEST}; refusing to write into it")
    return None


def scene_assignment(preset: Preset) -> dict[str, list[str]]:
    """Split kind -> scene names. Tiny reuses every scene (with disjoint start/goal pools)."""
    names = preset.scene_names()
    if preset.reuse_scenes:
        return {"train": names, "val": names, "test": names}
    a, b, _ = preset.scene_splits
    return {"train": names[:a], "val": names[a:a + b], "test": names[a + b:]}


def make_dataset(preset: str | Preset, out: Path, seed: int = 0, rirs: str = "full", progress: bool = True,
                 workers: int | None = None) -> dict:
    """Generate (or resume) the tree for ``preset`` under ``out``; returns the manifest."""
    p = get_preset(preset)
    if rirs not in ("full", "lazy"):
        raise UserError(f"--rirs must be 'full' or 'lazy', not {rirs!r}")
    if not isinstance(seed, int) or seed < 0:
        raise UserError(f"--seed must be a non-negative integer, not {seed!r}")
    out = Path(out)
    old = _check_out(out, p, seed, rirs)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    ds = p.dataset
    scenes = p.scene_names()

    # sounds
    bank = soundbank.bank_names()
    names = sorted(n for n, _ in bank)
    unheard = soundbank.unheard_split(names, seed)
    heard = [n for n in names if n not in set(unheard)]
    man = old or {}
    man.update({
        "generator": "saavn", "format": "soundspaces-1.0", "preset": p.name, "seed": seed, "versions": _versions(),
        "status": "incomplete",
        "sounds": {"names": names, "families": {n: f for n, f in bank}, "person": list(soundbank.PERSONS),
                   "unheard": unheard, "telephone": soundbank.TELEPHONE, "sample_rate": soundbank.SR},
    })
    assign = scene_assignment(p)
    dsm = man.setdefault("datasets", {}).setdefault(ds, {})
    dsm.update({"scenes": scenes, "sample_rate": p.sample_rate, "grid_size": p.grid_size, "rirs": rirs,
                "obs_size": p.obs_size, "episode_version": "v1", "ism_order": p.ism_order,
                "scene_splits": assign,
                "scene_reuse": ("tiny reuses scenes across splits (disjoint start/goal pairs)" if p.reuse_scenes
                                else "val/test scenes unseen")})
    complete = list(man.get("complete_scenes", []))
    counts = man.setdefault("counts", {"scenes": {}})
    if not man.get("sounds_complete"):
        for name, fam in tqdm(bank, desc="sounds", disable=not progress, file=sys.stderr, leave=False):
            x = np.round(soundbank.synthesize(name, fam, seed) * 32767).astype(np.int16)
            atomic_write_bytes(out / "sounds" / "1s_all" / f"{name}.wav", wav_bytes(x, soundbank.SR))
        man["sounds_complete"] = True
        counts["sounds"] = len(bank)
        _write_manifest(out, man)

    split_sounds = {s: ([soundbank.TELEPHONE] if s.endswith("telephone") else
                        unheard if s == "test_multiple_unheard" else heard) for s in SPLITS}
    for si, scene in enumerate(tqdm(scenes, desc=f"scenes ({p.name})", disable=not progress, file=sys.stderr)):
        if scene in complete:
            continue
        counts["scenes"][scene] = _make_scene(p, out, seed, si, scene, assign, split_sounds, rirs, workers, progress)
        complete.append(scene)
        man["complete_scenes"] = complete
        _write_manifest(out, man)

    # top-level split files (episodes live in content/<scene>.json.gz)
    split_counts = {}
    for s in SPLITS:
        kind = ep.SPLIT_KIND[s]
        atomic_write_bytes(out / "datasets" / ds / "v1" / s / f"{s}.json.gz", gz_json({"episodes": []}))
        split_counts[s] = sum(counts["scenes"][sc]["episodes"].get(s, 0) for sc in assign[kind])
    dsm["splits"] = split_counts
    counts["rir_files"] = sum(c["rir_files"] for c in counts["scenes"].values())
    counts["nodes"] = sum(c["nodes"] for c in counts["scenes"].values())
    counts["bytes"] = _du(out)
    man["status"] = "complete"
    _write_manifest(out, man)
    return man


def _make_scene(p: Preset, out: Path, seed: int, si: int, scene: str, assign: dict, split_sounds: dict, rirs: str,
                workers: int, progress: bool) -> dict:
    ds = p.dataset
    plan = generate_floorplan(scene, p, np.random.default_rng([seed, si, 1]), Y_OFFSET[ds])
    # everything downstream uses the plan exactly as stored, so lazy synthesis later reproduces it bit for bit
    plan_json = json.loads(json.dumps(plan.to_json()))
    plan = FloorPlan.from_json(plan_json)
    graph = write_metadata(out, ds, plan, {"acoustics": _acoustic_params(p, seed)})
    obs = render.render_all(plan, range(len(plan.nodes)), THETAS, p.obs_size)
    write_observations(out, ds, scene, obs)
    pairs, steps = ep.valid_pairs(plan, graph)
    pools = ep.split_pairs(pairs, np.random.default_rng([seed, si, 2]), p.reuse_scenes)
    n_eps = {}
    for k, s in enumerate(SPLITS):
        kind = ep.SPLIT_KIND[s]
        if scene not in assign[kind]:
            continue
        eps = ep.make_episodes(plan, graph, ds, scene, pools[kind], steps, p.episodes.get(s, 0), split_sounds[s],
                               np.random.default_rng([seed, si, 3, k]))
        atomic_write_bytes(out / "datasets" / ds / "v1" / s / "content" / f"{scene}.json.gz", gz_json({"episodes": eps}))
        n_eps[s] = len(eps)
    n_rir = 0
    if rirs == "full":
        compute_scene_rirs(plan_json, out, ds, p.sample_rate, p.ism_order, seed, workers, progress)
        n_rir = len(plan.nodes) ** 2 * 4
    return {"nodes": len(plan.nodes), "edges": len(plan.edges), "rooms": len(plan.rooms), "rir_files": n_rir,
            "valid_pairs": len(pairs), "episodes": n_eps}


def _write_manifest(out: Path, man: dict) -> None:
    atomic_write_text(out / MANIFEST, json.dumps(man, indent=1, sort_keys=False) + "\n")


def _du(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(dirpath, f))
            except OSError:
                pass
    return total
