"""`saavn data rirs`: fill a lazy tree's RIRs in shards, so N processes or hosts sharing the root work together.

The work is every (scene, source) batch in a fixed order (scenes sorted, sources ascending); shard I of N takes
items k with k % N == I, so shards never overlap and any split of the work writes the same files (the synthesis is
seeded per source). A batch is skipped when its marker file (written last) exists, so an interrupted shard resumes
where it stopped; each file is renamed into place whole, so readers — and a racing duplicate shard — only ever see
complete files. Each shard keeps ``<root>/rir_shards/<dataset>/shard-I-of-N.json`` (done / total / seconds, written
atomically) and the last shard to find every batch present marks the manifest ``rirs_complete``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

from tqdm import tqdm

from ...atomic import atomic_write_text
from ...errors import UserError
from ..layout import MANIFEST
from .acoustics import simulator_mismatch
from .lazy import LazyRirSynthesizer


def parse_shard(spec: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in str(spec).split("/"))
    except ValueError:
        raise UserError(f"--shard must look like I/N (e.g. 0/4), not {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard {spec}: need 0 <= I < N")
    return i, n


def work_items(synth: LazyRirSynthesizer, scenes: list[str]) -> list[tuple[str, int]]:
    return [(s, k) for s in sorted(scenes) for k in range(synth.num_nodes(s))]


def _manifest(root: Path) -> dict:
    path = root / MANIFEST
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not a generated saavn tree ({exc}); make one with `saavn data make --rirs lazy`") from None


_S: dict = {}


def _init(root: str, dataset: str) -> None:
    _S["synth"] = LazyRirSynthesizer(root, dataset, cache_sources=0)


def _job(item: tuple[str, int]) -> int:
    synth = _S["synth"]
    if synth.batch_done(*item):
        return 0
    synth.compute_batch(*item)
    return 1


def select_scenes(dsm: dict, spec: str | None) -> list[str]:
    """The scenes ``--scenes`` names: all (None), a split kind's (train / val / test, from the manifest's scene
    assignment) or a comma-separated list of scene names."""
    scenes = list(dsm["scenes"])
    if not spec:
        return scenes
    assign = dsm.get("scene_splits") or {}
    if spec in ("train", "val", "test"):
        return [s for s in scenes if s in set(assign.get(spec, []))]
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [s for s in names if s not in scenes]
    if unknown:
        raise UserError(f"--scenes: {', '.join(unknown)} not in this tree (train, val, test or scene names)")
    return names


def fill_shard(root: str | Path, dataset: str, shard: tuple[int, int] = (0, 1), workers: int = 1,
               progress: bool = True, scenes: str | None = None) -> dict:
    """Compute this shard's missing batches (of every scene, or those ``scenes`` selects: see select_scenes);
    returns {done, computed, total, seconds, complete}. Shards split the selected scenes' batches."""
    root = Path(root)
    man = _manifest(root)
    dsm = (man.get("datasets") or {}).get(dataset)
    if not dsm:
        raise UserError(f"{root}: no dataset {dataset!r} in {MANIFEST}")
    if dsm.get("rirs") != "lazy":
        raise UserError(f"{root}: made with --rirs {dsm.get('rirs')}; `data rirs` fills trees made with --rirs lazy")
    if man.get("status") != "complete":
        raise UserError(f"{root}: `saavn data make` has not finished this tree; re-run it first")
    why = simulator_mismatch(man)
    if why:
        raise UserError(f"{root}: cannot fill: {why}")
    i, n = shard
    synth = LazyRirSynthesizer(root, dataset, cache_sources=0)
    items = work_items(synth, dsm["scenes"])
    mine = work_items(synth, select_scenes(dsm, scenes))[i::n]
    todo = [it for it in mine if not synth.batch_done(*it)]
    prog_path = root / "rir_shards" / dataset / f"shard-{i}-of-{n}.json"
    t0 = time.monotonic()
    state = {"shard": f"{i}/{n}", "total": len(mine), "done": len(mine) - len(todo), "computed": 0, "seconds": 0.0}

    def report() -> None:
        state["seconds"] = round(time.monotonic() - t0, 1)
        atomic_write_text(prog_path, json.dumps(state) + "\n")

    report()
    bar = tqdm(total=len(mine), initial=state["done"], desc=f"rirs shard {i}/{n}", unit="src", disable=not progress,
               file=sys.stderr)
    last = time.monotonic()
    if workers > 1 and "fork" in mp.get_all_start_methods():
        pool = mp.get_context("fork").Pool(workers, initializer=_init, initargs=(str(root), dataset))
        results = pool.imap(_job, todo)
    else:
        pool = None
        _init(str(root), dataset)
        results = map(_job, todo)
    try:
        for computed in results:
            state["done"] += 1
            state["computed"] += computed
            bar.update()
            if time.monotonic() - last > 5.0:
                report()
                last = time.monotonic()
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        bar.close()
    report()
    state["complete"] = _mark_complete_if_done(root, dataset, synth, items)
    return state


def _mark_complete_if_done(root: Path, dataset: str, synth: LazyRirSynthesizer, items: list) -> bool:
    if not all(synth.batch_done(*it) for it in items):
        return False
    man = _manifest(root)
    dsm = man["datasets"][dataset]
    if not dsm.get("rirs_complete"):
        dsm["rirs_complete"] = True
        atomic_write_text(root / MANIFEST, json.dumps(man, indent=1, sort_keys=False) + "\n")
    return True
