"""``saavn data check``: validate a SoundSpaces 1.0 tree (real or generated); one line per problem."""

from __future__ import annotations

import math
import os
import random
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.io import wavfile

from ..errors import DataError
from . import layout
from .loader import SoundSpacesData, _read_wav_samples, load_graph, read_points
from .safe_pickle import safe_load


@dataclass
class CheckReport:
    problems: list[str] = field(default_factory=list)
    summary: dict[str, object] = field(default_factory=dict)

    def add(self, path: Path | str, what: str) -> None:
        self.problems.append(f"{path}: {what}")


def _count_files(d: Path) -> int:
    try:
        with os.scandir(d) as it:
            return sum(1 for e in it if e.name.endswith(".wav"))
    except OSError:
        return 0


def check_tree(root: str | Path, dataset: str, rir_sample: int = 64, seed: int = 0) -> CheckReport:
    """Check every part of the layout; collects problems instead of stopping at the first."""
    rep = CheckReport()
    try:
        data = SoundSpacesData(root, dataset)
    except DataError as exc:
        rep.problems.append(str(exc))
        return rep
    rng = random.Random(seed)
    rep.summary["dataset"] = dataset
    rep.summary["generated"] = data.manifest is not None
    rep.summary["sample_rate"] = data.sample_rate
    rep.summary["grid_size"] = data.grid_size
    rep.summary["scenes"] = len(data.scene_names)
    node_counts, edge_counts, rir_files = [], [], 0
    scene_nodes: dict[str, set[int]] = {}
    for name in data.scene_names:
        mdir = layout.metadata_dir(data.root, dataset, name)
        try:
            graph = load_graph(mdir / "graph.pkl")
        except DataError as exc:
            rep.problems.append(str(exc))
            continue
        nodes = set(int(n) for n in graph.nodes)
        scene_nodes[name] = nodes
        node_counts.append(len(nodes))
        edge_counts.append(graph.number_of_edges())
        _check_graph(rep, data, mdir, graph, nodes)
        _check_observations(rep, data, name, nodes)
        rir_files += _check_rirs(rep, data, name, sorted(nodes), rir_sample, rng)
    rep.summary["nodes_mean"] = round(float(np.mean(node_counts)), 1) if node_counts else 0
    rep.summary["edges_total"] = int(sum(edge_counts))
    rep.summary["rir_files"] = rir_files
    rep.summary["rirs"] = "lazy" if data.lazy_rirs else "files"
    _check_sounds(rep, data)
    _check_episodes(rep, data, scene_nodes)
    _check_split_properties(rep, data)
    return rep


SPLIT_KINDS = ("train", "val", "test")


def split_properties(data: SoundSpacesData) -> dict:
    """What a result on this tree can claim: which scenes each split kind (train/val/test, by the split name's
    prefix) plays in, whether those scene sets are disjoint (the paper's unseen-scene setting), and per split the
    episode count, the distinct (scene, start, goal) episodes and the repeats among them."""
    scenes: dict[str, set[str]] = {k: set() for k in SPLIT_KINDS}
    per_split: dict[str, dict] = {}
    for split in data.splits():
        try:
            eps = data.episodes(split)
        except DataError:
            continue  # reported by _check_episodes
        keys = [(e.scene, layout.position_key(e.start_position), layout.position_key(e.goal_position)) for e in eps]
        kind = split.split("_", 1)[0]
        if kind in scenes:
            scenes[kind].update(e.scene for e in eps)
        per_split[split] = {"episodes": len(eps), "distinct": len(set(keys)), "repeats": len(keys) - len(set(keys)),
                            "scenes": len({e.scene for e in eps})}
    shared = {f"{a}/{b}": sorted(scenes[a] & scenes[b]) for i, a in enumerate(SPLIT_KINDS)
              for b in SPLIT_KINDS[i + 1:] if scenes[a] and scenes[b]}
    return {"scenes": {k: len(v) for k, v in scenes.items()}, "shared_scenes": {k: v for k, v in shared.items() if v},
            "scene_disjoint": not any(shared.values()), "splits": per_split}


def scene_relation(data: SoundSpacesData, train_split: str, split: str) -> dict:
    """Whether ``split`` plays in the houses ``train_split`` trains in: kind 'unseen' (none of them: the paper's
    setting, a result says how the agent generalises), 'seen' (all: it says how well the agent knows its houses)
    or 'mixed'; with the counts. kind 'unknown' when the training split is not in this tree."""
    houses = {e.scene for e in data.episodes(split)}
    try:
        trained = {e.scene for e in data.episodes(train_split)}
    except DataError:
        return {"kind": "unknown", "split": split, "train_split": train_split, "houses": len(houses), "trained_in": 0}
    shared = houses & trained
    kind = "unseen" if not shared else "seen" if shared == houses else "mixed"
    return {"kind": kind, "split": split, "train_split": train_split, "houses": len(houses), "trained_in": len(shared)}


def scenes_sentence(rel: dict) -> str:
    """One line for a results table: which houses its episodes play in, against the training split's."""
    n, k, train = rel["houses"], rel["trained_in"], rel["train_split"]
    return {"unseen": f"scenes: UNSEEN — {rel['split']} plays {n} house(s), none of them in {train}",
            "seen": f"scenes: SEEN — {rel['split']} plays {n} house(s), all of them training houses of {train} "
                    "(this measures the houses it trained in, not generalisation)",
            "mixed": f"scenes: MIXED — {rel['split']} plays {n} house(s), {k} of them training houses of {train}",
            "unknown": f"scenes: {rel['split']} plays {n} house(s); the training split {train} is not in this tree",
            }[rel["kind"]]


def _check_split_properties(rep: CheckReport, data: SoundSpacesData) -> None:
    """States the split properties in the summary; a generated tree that declares scene splits (every preset but
    tiny's shared scenes) must keep them disjoint and must not repeat an evaluation episode."""
    props = split_properties(data)
    rep.summary["split_scenes"] = " / ".join(f"{k} {n}" for k, n in props["scenes"].items())
    rep.summary["scene_disjoint"] = ("yes" if props["scene_disjoint"] else
                                     "no: " + "; ".join(f"{k} share {len(v)}" for k, v in props["shared_scenes"].items()))
    rep.summary["split_episodes"] = ", ".join(
        f"{s} {d['distinct']}/{d['episodes']} distinct" for s, d in sorted(props["splits"].items()))
    dmeta = ((data.manifest or {}).get("datasets") or {}).get(data.dataset, {})
    assign = dmeta.get("scene_splits") or {}
    if data.manifest is None or not assign or assign.get("train") == assign.get("test"):
        return  # a real release is checked as it is; tiny shares its scenes on purpose (disjoint start/goal pools)
    where = layout.episodes_root(data.root, data.dataset) / data.version
    for k, v in props["shared_scenes"].items():
        rep.add(where, f"{k} splits share scenes {', '.join(v[:5])}{' ...' if len(v) > 5 else ''}: "
                       "a held-out result needs disjoint scenes")
    for split, d in sorted(props["splits"].items()):
        if not split.startswith("train") and d["repeats"]:
            rep.add(where / split, f"{d['repeats']} repeated (scene, start, goal) episodes in an evaluation split")


def _check_graph(rep: CheckReport, data: SoundSpacesData, mdir: Path, graph, nodes: set[int]) -> None:
    """points.txt against the graph's points, unique position keys, edge lengths of one grid step."""
    pts_path = mdir / "points.txt"
    try:
        pts = read_points(pts_path, data.dataset)
    except DataError as exc:
        rep.problems.append(str(exc))
        pts = {}
    keys: Counter[str] = Counter()
    for n in sorted(nodes):
        p = graph.nodes[n].get("point")
        if p is None:
            rep.add(mdir / "graph.pkl", f"node {n} has no 'point' attribute")
            continue
        p = np.asarray(p, dtype=np.float64).reshape(-1)
        keys[layout.position_key(p)] += 1
        if pts and n not in pts:
            rep.add(pts_path, f"graph node {n} has no row")
        elif pts and np.abs(pts[n] - p).max() > 1e-3:
            rep.add(pts_path, f"row {n} {np.round(pts[n], 3).tolist()} (sim frame) differs from graph point "
                              f"{np.round(p, 3).tolist()}")
    for k, c in keys.items():
        if c > 1:
            rep.add(mdir / "graph.pkl", f"{c} nodes share position key {k}")
    for u, v in graph.edges:
        d = float(np.linalg.norm(np.asarray(graph.nodes[u]["point"]) - np.asarray(graph.nodes[v]["point"])))
        if abs(d - data.grid_size) > 0.05 * data.grid_size:
            rep.add(mdir / "graph.pkl", f"edge {u}-{v} has length {d:.3f} m, grid is {data.grid_size} m")
            break


def _check_observations(rep: CheckReport, data: SoundSpacesData, scene: str, nodes: set[int]) -> None:
    path = layout.observations_path(data.root, data.dataset, scene)
    if not path.is_file():
        rep.add(path, "missing")
        return
    try:
        table = safe_load(path)
    except DataError as exc:
        rep.problems.append(str(exc))
        return
    if not isinstance(table, dict):
        rep.add(path, "expected a dict keyed by (node, rotation)")
        return
    missing = [(n, t) for n in sorted(nodes) for t in layout.THETAS if (n, t) not in table]
    if missing:
        rep.add(path, f"{len(missing)} (node, rotation) entries missing, e.g. {missing[0]}")
    shapes = set()
    for key, obs in table.items():
        if not isinstance(obs, dict):
            rep.add(path, f"entry {key} is not a dict")
            return
        rgb, depth = obs.get("rgb"), obs.get("depth")
        if rgb is not None:
            rgb = np.asarray(rgb)
            if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                rep.add(path, f"entry {key}: rgb is {rgb.dtype}{rgb.shape}, expected uint8 (H, W, 3)")
                return
        if depth is None:
            rep.add(path, f"entry {key}: no depth")
            return
        depth = np.asarray(depth)
        if depth.ndim not in (2, 3) or not np.issubdtype(depth.dtype, np.floating):
            rep.add(path, f"entry {key}: depth is {depth.dtype}{depth.shape}, expected float (H, W, 1)")
            return
        if depth.size and (float(depth.min()) < -1e-6 or float(depth.max()) > 1 + 1e-6):
            rep.add(path, f"entry {key}: depth outside [0, 1]")
            return
        shapes.add(depth.shape[:2])
    if len(shapes) > 1:
        rep.add(path, f"observations have mixed sizes {sorted(shapes)}")
    rep.summary.setdefault("obs_size", sorted(shapes)[0] if shapes else None)


def _check_rirs(rep: CheckReport, data: SoundSpacesData, scene: str, nodes: list[int], sample: int,
                rng: random.Random) -> int:
    rdir = layout.rir_dir(data.root, data.dataset, scene)
    if data.lazy_rirs:
        return sum(_count_files(rdir / str(a)) for a in layout.THETAS)
    if not rdir.is_dir():
        rep.add(rdir, "missing (no binaural RIRs for this scene)")
        return 0
    count = 0
    for az in layout.THETAS:
        d = rdir / str(az)
        if not d.is_dir():
            rep.add(d, "missing azimuth folder")
            continue
        count += _count_files(d)
    for _ in range(min(sample, len(nodes) ** 2 * 4)):
        r, s, az = rng.choice(nodes), rng.choice(nodes), rng.choice(layout.THETAS)
        path = layout.rir_path(data.root, data.dataset, scene, az, r, s)
        if not path.exists():
            continue  # the partial release lacks RIRs for unreachable nodes: silence, as the original
        try:
            sr, x = _read_wav_samples(path)   # float32/PCM wavs and the compact µ-law form
        except (ValueError, OSError, EOFError) as exc:
            rep.add(path, f"unreadable wav ({exc})")
            continue
        if sr != data.sample_rate:
            rep.add(path, f"sample rate {sr} Hz, expected {data.sample_rate} Hz")
        elif x.size and (x.ndim != 2 or x.shape[1] != 2):
            rep.add(path, f"shape {x.shape}, expected (T, 2)")
        elif x.size and not np.isfinite(x).all():
            rep.add(path, "contains NaN/inf")
    return count


def _check_sounds(rep: CheckReport, data: SoundSpacesData) -> None:
    sdir = layout.sounds_dir(data.root)
    files = sorted(sdir.glob("*.wav")) if sdir.is_dir() else []
    if not files:
        rep.add(sdir, "no sound clips (*.wav)")
        return
    for f in files:
        try:
            sr, x = wavfile.read(f)
        except (ValueError, OSError, EOFError) as exc:
            rep.add(f, f"unreadable wav ({exc})")
            continue
        if x.size == 0:
            rep.add(f, "empty clip")
    rep.summary["sounds"] = len(files)


def _check_episodes(rep: CheckReport, data: SoundSpacesData, scene_nodes: dict[str, set[int]]) -> None:
    counts: dict[str, int] = {}
    names = set(p.stem for p in layout.sounds_dir(data.root).glob("*.wav"))
    splits = data.splits()
    if not splits:
        rep.add(layout.episodes_root(data.root, data.dataset) / data.version, "no episode splits")
    for split in splits:
        try:
            eps = data.episodes(split)
        except DataError as exc:
            rep.problems.append(str(exc))
            continue
        counts[split] = len(eps)
        reported = 0
        for ep in eps:
            where = layout.split_dir(data.root, data.dataset, data.version, split) / "content" / f"{ep.scene}.json.gz"
            problem = None
            if ep.scene not in scene_nodes:
                problem = f"episode {ep.episode_id}: scene '{ep.scene}' has no metadata"
            else:
                scene = data.scene(ep.scene)
                for label, pos in (("start", ep.start_position), ("goal", ep.goal_position)):
                    try:
                        scene.node_at(pos)
                    except DataError:
                        problem = f"episode {ep.episode_id}: {label} position {layout.position_key(pos)} is no node"
                        break
                q = np.asarray(ep.start_rotation)
                if problem is None and (q.shape != (4,) or not math.isclose(float(np.linalg.norm(q)), 1, abs_tol=1e-3)):
                    problem = f"episode {ep.episode_id}: start_rotation is not a unit quaternion"
                if problem is None and names and ep.sound not in names:
                    problem = f"episode {ep.episode_id}: sound '{ep.sound}' is not in sounds/1s_all"
            if problem:
                reported += 1
                if reported <= 5:
                    rep.add(where, problem)
        if reported > 5:
            rep.add(layout.split_dir(data.root, data.dataset, data.version, split),
                    f"{reported - 5} more bad episodes not listed")
    rep.summary["splits"] = counts
