"""Loader for a data root in the SoundSpaces 1.0 layout — real Replica/Matterport3D trees and generated ones alike.

Everything is lazy: a scene's graph is read when the scene is first asked for, RIR wavs on first use (byte-bounded
LRU), observations per scene pickle.  Missing/empty/unreadable RIRs are silence with a counted warning, as in the
original SoundSpaces code — except on a generated tree whose manifest says ``"rirs": "lazy"``, where a missing RIR
is synthesised with the same acoustic model and cached into the tree.
"""

from __future__ import annotations

import gzip
import json
import logging
import math
import os
import threading
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Iterable

import networkx as nx
import numpy as np
from scipy.io import wavfile
from scipy.signal import resample as scipy_resample
from scipy.signal import resample_poly

from ..cache import ByteLRU
from ..errors import DataError
from . import layout
from .background import BackgroundRirs
from .rirfile import read_wav_samples as _read_wav_samples  # (also what env/rir_index.py imports)
from .safe_pickle import safe_load

log = logging.getLogger(__name__)

RirFn = Callable[[int, int, int], np.ndarray]
ObsFn = Callable[[int, int], dict]
UNREACHABLE = 10**6


@dataclass(frozen=True)
class Episode:
    """One navigation episode as stored in ``content/<scene>.json.gz``."""

    episode_id: str
    scene: str
    start_position: tuple[float, float, float]
    start_rotation: tuple[float, float, float, float]
    goal_position: tuple[float, float, float]
    sound: str
    geodesic_distance: float
    num_action: int
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def start_theta(self) -> int:
        return layout.theta_from_quaternion(self.start_rotation)

    @classmethod
    def from_json(cls, ep: dict, source: str) -> "Episode":
        try:
            scene = str(ep["scene_id"]).replace("\\", "/").split("/")[0]
            info = ep.get("info") or {}
            sound = str(info.get("sound", "telephone"))
            if sound.endswith(".wav"):
                sound = sound[:-4]
            return cls(
                episode_id=str(ep["episode_id"]),
                scene=scene,
                start_position=tuple(float(v) for v in ep["start_position"]),
                start_rotation=tuple(float(v) for v in ep["start_rotation"]),
                goal_position=tuple(float(v) for v in ep["goals"][0]["position"]),
                sound=sound,
                geodesic_distance=float(info.get("geodesic_distance", math.nan)),
                num_action=int(info.get("num_action", -1)),
                raw=ep,
            )
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise DataError(f"{source}: malformed episode {ep.get('episode_id', '?')!r}: {exc!r}") from None


class Scene:
    """A scene's navigation graph, RIRs and pre-rendered observations."""

    def __init__(self, name: str, graph: nx.Graph, grid_size: float, rir_fn: RirFn | None = None,
                 obs_fn: ObsFn | None = None) -> None:
        self.name = name
        self.grid_size = float(grid_size)
        self.graph = graph
        self._rir_fn = rir_fn
        self._obs_fn = obs_fn
        self.nodes = np.array(sorted(graph.nodes), dtype=np.int64)
        self.positions: dict[int, np.ndarray] = {}
        for n in self.nodes:
            attrs = graph.nodes[int(n)]
            if "point" not in attrs:
                raise DataError(f"scene {name}: graph node {int(n)} has no 'point' attribute")
            self.positions[int(n)] = np.asarray(attrs["point"], dtype=np.float64).reshape(3)
        self._key_to_node = {layout.position_key(p): n for n, p in self.positions.items()}
        self._row = {int(n): i for i, n in enumerate(self.nodes)}
        self._lock = threading.Lock()
        self._forward: dict[tuple[int, int], int | None] = {}
        self._build_forward_table()

    @classmethod
    def from_graph(cls, name: str, graph: nx.Graph, grid_size: float, rir_fn: RirFn | None = None,
                   obs_fn: ObsFn | None = None) -> "Scene":
        """Scene over an in-memory graph (tests, tools); RIR/observation callbacks are optional."""
        return cls(name, graph, grid_size, rir_fn, obs_fn)

    # --- geometry --------------------------------------------------------------------------------------------
    def node_at(self, xyz: Iterable[float]) -> int:
        key = layout.position_key(xyz)
        try:
            return self._key_to_node[key]
        except KeyError:
            raise DataError(f"scene {self.name}: position {key} matches no graph node") from None

    def _build_forward_table(self) -> None:
        # SoundSpaces' rule: forward goes to the neighbour whose round(deg(atan2(dz, dx))) % 360 == orientation.
        for n in self.nodes:
            n = int(n)
            p = self.positions[n]
            for m in self.graph.neighbors(n):
                q = self.positions[int(m)]
                ang = int(round(math.degrees(math.atan2(q[2] - p[2], q[0] - p[0])))) % 360
                self._forward[(n, ang)] = int(m)

    def neighbor_in_direction(self, node: int, orientation: int) -> int | None:
        return self._forward.get((int(node), int(orientation) % 360))

    @cached_property
    def _dist(self) -> np.ndarray:
        n = len(self.nodes)
        dist = np.full((n, n), UNREACHABLE, dtype=np.int32)
        for src, lengths in nx.all_pairs_shortest_path_length(self.graph):
            i = self._row[int(src)]
            for dst, d in lengths.items():
                dist[i, self._row[int(dst)]] = d
        return dist

    def geodesic_steps(self, a: int, b: int) -> int:
        return int(self._dist[self._row[int(a)], self._row[int(b)]])

    def geodesic_distance(self, a: int, b: int) -> float:
        steps = self.geodesic_steps(a, b)
        return math.inf if steps >= UNREACHABLE else steps * self.grid_size

    def euclidean_distance(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.positions[int(a)] - self.positions[int(b)]))

    def node_index(self, node: int) -> int:
        """Row of ``node`` in :attr:`nodes` (for dense per-node tables)."""
        return self._row[int(node)]

    # --- sensors ---------------------------------------------------------------------------------------------
    def rir(self, receiver: int, source: int, azimuth: int) -> np.ndarray:
        """Binaural RIR (T, 2) float32 from ``source`` to ``receiver`` heard facing ``azimuth``."""
        if self._rir_fn is None:
            return np.zeros((1, 2), np.float32)
        return self._rir_fn(int(receiver), int(source), int(azimuth))

    def observation(self, node: int, theta: int) -> dict:
        if self._obs_fn is None:
            raise DataError(f"scene {self.name}: no observations available")
        return self._obs_fn(int(node), int(theta) % 360)


class SoundBank:
    """The 1-second source clips of ``sounds/1s_all``; waveforms resampled to the RIR rate on demand."""

    def __init__(self, clips: dict[str, Callable[[], tuple[int, np.ndarray]]], unheard: Iterable[str] = (),
                 person: Iterable[str] = (), goal: Iterable[str] | None = None) -> None:
        self._clips = clips
        self.names: list[str] = sorted(clips)
        self._index = {n: i for i, n in enumerate(self.names)}
        self.unheard: list[str] = [n for n in unheard if n in self._index]
        self.person: list[str] = [n for n in person if n in self._index] or [n for n in self.names
                                                                            if n.startswith("person")]
        # the goal sound(s) of the task (the manifest's 'telephone', else a clip named telephone): never an
        # attacker sound in training (AttackerConfig.cat_pool 'heard')
        self.goal: list[str] = [n for n in (["telephone"] if goal is None else goal) if n in self._index]
        self._cache: dict[tuple, np.ndarray] = {}
        self._lock = threading.Lock()

    @classmethod
    def from_dir(cls, path: Path, unheard: Iterable[str] = (), person: Iterable[str] = (),
                 goal: Iterable[str] | None = None) -> "SoundBank":
        files = sorted(Path(path).glob("*.wav"))
        if not files:
            raise DataError(f"{path}: no sound clips (*.wav) found")
        return cls({f.stem: (lambda f=f: _read_wav(f)) for f in files}, unheard, person, goal)

    @classmethod
    def from_waveforms(cls, clips: dict[str, tuple[int, np.ndarray]], unheard: Iterable[str] = (),
                       person: Iterable[str] = ()) -> "SoundBank":
        return cls({k: (lambda v=v: v) for k, v in clips.items()}, unheard, person)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        name = name[:-4] if name.endswith(".wav") else name
        try:
            return self._index[name]
        except KeyError:
            raise DataError(f"unknown sound '{name}' (the bank has {len(self.names)} clips)") from None

    def name_of(self, name_or_index: str | int) -> str:
        if isinstance(name_or_index, (int, np.integer)):
            return self.names[int(name_or_index)]
        return self.names[self.index(name_or_index)]

    def waveform(self, name_or_index: str | int, sr: int, amplitude: str = "pcm", resample: str = "fft"
                 ) -> np.ndarray:
        """Exactly one second at ``sr`` (float32, mono): scaled, resampled, then zero-padded or trimmed.

        Defaults = SoundSpaces 1.0 (soundspaces/simulator.py ``_load_sound_sources``: ``wavfile.read`` and, for a
        rate other than the RIRs', ``scipy.signal.resample(audio_data, RIR_SAMPLING_RATE)``): ``amplitude='pcm'``
        keeps integer samples on their PCM scale (int16: ±32767), ``'unit'`` divides them by the dtype's maximum
        (float clips are used as stored either way); ``resample='fft'`` is scipy.signal.resample to
        round(n·sr/native) samples (= SoundSpaces' sr samples for its 1-s clips), ``'poly'`` resample_poly.
        """
        if amplitude not in ("pcm", "unit") or resample not in ("fft", "poly"):
            raise ValueError(f"amplitude {amplitude!r} / resample {resample!r}: expected pcm|unit / fft|poly")
        name = self.name_of(name_or_index)
        key = (name, int(sr), amplitude, resample)
        with self._lock:
            hit = self._cache.get(key)
        if hit is not None:
            return hit
        native_sr, raw = self._clips[name]()
        raw = np.asarray(raw)
        x = raw.astype(np.float32)  # exact for int16 PCM
        if amplitude == "unit" and np.issubdtype(raw.dtype, np.integer):
            x = x / float(np.iinfo(raw.dtype).max)  # float32, as saavn did before
        if x.ndim == 2:
            x = x.mean(axis=1)
        if native_sr != sr:
            if resample == "fft":
                x = scipy_resample(x.astype(np.float64), int(round(len(x) * sr / native_sr)))
            else:
                g = math.gcd(int(native_sr), int(sr))
                x = resample_poly(x, sr // g, native_sr // g).astype(np.float32)
        out = np.zeros(sr, np.float32)
        out[: min(sr, len(x))] = x[:sr]
        out.setflags(write=False)
        with self._lock:
            self._cache[key] = out
        return out


def _read_wav(path: Path) -> tuple[int, np.ndarray]:
    """(rate, samples as stored): the scaling is SoundBank.waveform's (``amplitude``)."""
    try:
        sr, x = wavfile.read(path)
    except (ValueError, OSError) as exc:
        raise DataError(f"{path}: unreadable wav ({exc})") from None
    return int(sr), x


def _read_json_gz(path: Path) -> Any:
    try:
        with gzip.open(path, "rt") as fh:
            return json.load(fh)
    except (OSError, EOFError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a readable gzipped JSON file ({exc})") from None


class SoundSpacesData(BackgroundRirs):
    """A data root in the SoundSpaces 1.0 layout for one dataset (``replica`` or ``mp3d``)."""

    def __init__(self, root: str | Path, dataset: str, rir_cache_bytes: int = 512 << 20,
                 version: str | None = None, background_rirs: bool | None = None,
                 missing_rirs: str = "silence") -> None:
        layout.check_dataset(dataset)
        self.root = Path(root)
        self.dataset = dataset
        if not self.root.is_dir():
            raise DataError(f"data root not found: {self.root}")
        meta = self.root / "metadata" / dataset
        if not meta.is_dir():
            raise DataError(f"{meta}: missing (not a SoundSpaces data root for dataset '{dataset}')")
        self.manifest: dict | None = None
        mpath = self.root / layout.MANIFEST
        if mpath.is_file():
            try:
                self.manifest = json.loads(mpath.read_text())
            except json.JSONDecodeError as exc:
                raise DataError(f"{mpath}: not valid JSON ({exc})") from None
        dmeta = ((self.manifest or {}).get("datasets") or {}).get(dataset, {})
        self.sample_rate = int(dmeta.get("sample_rate", layout.SAMPLE_RATE[dataset]))
        self.grid_size = float(dmeta.get("grid_size", layout.GRID_SIZE[dataset]))
        # a lazy tree whose RIRs were all precomputed (`saavn data rirs`) behaves exactly like a full one
        self.lazy_rirs = dmeta.get("rirs") == "lazy" and not dmeta.get("rirs_complete", False)
        if self.lazy_rirs:
            from .generate.acoustics import simulator_mismatch

            why = simulator_mismatch(self.manifest)
            if why:  # its missing RIRs would come from another simulator than those on disk
                raise DataError(f"{self.root} is a lazy tree: {why}")
        # environments on it never wait for synthesis (a background pool; play where RIRs exist): the manifest of a
        # large preset asks for it; the caller's ``background_rirs`` replaces that (the evaluator: False, scores must
        # not depend on how far synthesis got); the operator's SAAVN_RIR_BACKGROUND=0/1 overrides both (0: exact,
        # synchronous lazy synthesis)
        env = os.environ.get("SAAVN_RIR_BACKGROUND", "")
        wanted = bool(dmeta.get("rir_background", False)) if background_rirs is None else background_rirs
        self.background_rirs = self.lazy_rirs and (env == "1" if env in ("0", "1") else wanted)
        self.scene_names = sorted(p.name for p in meta.iterdir() if (p / "graph.pkl").is_file())
        if not self.scene_names:
            raise DataError(f"{meta}: no scenes (no <scene>/graph.pkl)")
        self.version = version or self._detect_version()
        self.rir_warnings = 0
        if missing_rirs not in ("silence", "error"):
            raise DataError(f"missing_rirs {missing_rirs!r} must be silence or error")
        self.missing_rirs = missing_rirs
        self._rir_cache: ByteLRU[np.ndarray] = ByteLRU(rir_cache_bytes)
        self._rir_dirs: dict[str, str] = {}
        self._scenes: dict[str, Scene] = {}
        self._obs: dict[str, dict] = {}
        self._lock = threading.RLock()
        self._synth = None
        self._ready: set[tuple[str, int]] = set()
        self._asked: set[tuple[str, int]] = set()  # sources requested of the background pool (for rir_stats)
        self._pool = None

    # --- episodes --------------------------------------------------------------------------------------------
    def _detect_version(self) -> str:
        eroot = layout.episodes_root(self.root, self.dataset)
        versions = sorted(p.name for p in eroot.iterdir() if p.is_dir()) if eroot.is_dir() else []
        if "v1" in versions or not versions:
            return "v1"
        return versions[0]

    def splits(self) -> list[str]:
        vdir = layout.episodes_root(self.root, self.dataset) / self.version
        if not vdir.is_dir():
            return []
        return sorted(p.name for p in vdir.iterdir() if p.is_dir())

    def episodes(self, split: str, scenes: Iterable[str] | None = None) -> list[Episode]:
        sdir = layout.split_dir(self.root, self.dataset, self.version, split)
        if not sdir.is_dir():
            known = ", ".join(self.splits()) or "none"
            raise DataError(f"split '{split}' not found under {sdir.parent} (available: {known})")
        out: list[Episode] = []
        top = layout.split_file(self.root, self.dataset, self.version, split)
        if top.is_file():
            out.extend(Episode.from_json(e, str(top)) for e in _read_json_gz(top).get("episodes", []))
        wanted = set(scenes) if scenes is not None else None
        content = sdir / "content"
        if content.is_dir():
            for f in sorted(content.glob("*.json.gz")):
                scene = f.name[: -len(".json.gz")]
                if wanted is not None and scene not in wanted:
                    continue
                out.extend(Episode.from_json(e, str(f)) for e in _read_json_gz(f).get("episodes", []))
        if wanted is not None:
            out = [e for e in out if e.scene in wanted]
        return out

    # --- sounds ----------------------------------------------------------------------------------------------
    @cached_property
    def sounds(self) -> SoundBank:
        snd = (self.manifest or {}).get("sounds", {})
        goal = [snd["telephone"]] if isinstance(snd.get("telephone"), str) else None
        return SoundBank.from_dir(layout.sounds_dir(self.root), snd.get("unheard", ()), snd.get("person", ()), goal)

    # --- scenes ----------------------------------------------------------------------------------------------
    def scene(self, name: str) -> Scene:
        with self._lock:
            if name in self._scenes:
                return self._scenes[name]
            if name not in self.scene_names:
                raise DataError(f"scene '{name}' not found under {self.root / 'metadata' / self.dataset}")
            graph = load_graph(layout.metadata_dir(self.root, self.dataset, name) / "graph.pkl")
            scene = Scene(name, graph, self.grid_size,
                          rir_fn=lambda r, s, a, n=name: self.rir(n, r, s, a),
                          obs_fn=lambda node, th, n=name: self.observation(n, node, th))
            self._scenes[name] = scene
            return scene

    def points(self, scene: str) -> dict[int, np.ndarray]:
        """points.txt rows converted to the simulator frame (index → xyz)."""
        path = layout.metadata_dir(self.root, self.dataset, scene) / "points.txt"
        return read_points(path, self.dataset)

    def rir_stats(self) -> dict[str, int]:
        """Counters for the services' Prometheus metrics (read at scrape time from another thread, no lock)."""
        pool = self._pool
        return {"missing": self.rir_warnings, "cache_hits": self._rir_cache.hits,
                "cache_misses": self._rir_cache.misses, "synthesis_requests": pool.requested if pool else 0,
                "sources_pending": sum(k not in self._ready for k in list(self._asked))}  # list(): one C call

    def rir(self, scene: str, receiver: int, source: int, azimuth: int) -> np.ndarray:
        key = (scene, receiver, source, azimuth)
        hit = self._rir_cache.get(key)
        if hit is not None:
            return hit
        rdir = self._rir_dirs.get(scene)
        if rdir is None:  # layout.rir_path as a plain string: pathlib costs ~60 µs a miss
            rdir = self._rir_dirs[scene] = str(layout.rir_dir(self.root, self.dataset, scene))
        path = f"{rdir}/{int(azimuth)}/{int(receiver)}_{int(source)}.wav"
        rir = self._read_rir(path)
        if rir is None and self.lazy_rirs:
            rir = self._synthesizer().synthesize(scene, receiver, source, azimuth)
        if rir is None:
            if self.missing_rirs == "error":
                raise DataError(f"RIR {path} is missing, empty or unreadable (missing_rirs=error: the data root is "
                                "incomplete; `saavn data check` lists what is missing)")
            with self._lock:
                self.rir_warnings += 1
                n = self.rir_warnings
            if n <= 5 or n & (n - 1) == 0:  # log the first few, then at powers of two
                log.warning("RIR %s missing/empty/unreadable: using silence (%d so far)", path, n)
            rir = np.zeros((1, 2), np.float32)
        rir = np.ascontiguousarray(rir, dtype=np.float32)
        rir.setflags(write=False)
        self._rir_cache.put(key, rir)
        return rir

    def _read_rir(self, path: Path | str) -> np.ndarray | None:
        try:
            sr, x = _read_wav_samples(path)
        except FileNotFoundError:
            return None
        except (ValueError, OSError, EOFError):
            return None
        if x.size == 0:
            return None
        if sr != self.sample_rate:
            raise DataError(f"{path}: sample rate {sr} Hz, expected {self.sample_rate} Hz for {self.dataset}")
        if x.ndim != 2 or x.shape[1] != 2:
            raise DataError(f"{path}: expected a binaural (T, 2) RIR, got shape {x.shape}")
        if np.issubdtype(x.dtype, np.integer):
            x = x.astype(np.float32) / float(np.iinfo(x.dtype).max)
        return x.astype(np.float32, copy=False)

    def _synthesizer(self):
        with self._lock:
            if self._synth is None:
                from .generate.lazy import LazyRirSynthesizer

                self._synth = LazyRirSynthesizer(self.root, self.dataset)
            return self._synth

    def observation(self, scene: str, node: int, theta: int) -> dict:
        with self._lock:
            table = self._obs.get(scene)
            if table is None:
                path = layout.observations_path(self.root, self.dataset, scene)
                if not path.is_file():
                    raise DataError(f"{path}: missing (scene observations are needed for visual input)")
                table = safe_load(path)
                if not isinstance(table, dict):
                    raise DataError(f"{path}: expected a dict keyed by (node, rotation)")
                self._obs[scene] = table
        try:
            return table[(int(node), int(theta))]
        except KeyError:
            raise DataError(f"scene {scene}: no observation for node {node} at rotation {theta}") from None


def load_graph(path: Path) -> nx.Graph:
    """graph.pkl via the restricted unpickler, rebuilt as a fresh ``nx.Graph`` (drops views cached by old nx)."""
    if not path.is_file():
        raise DataError(f"{path}: missing")
    g = safe_load(path)
    if not isinstance(g, nx.Graph):
        raise DataError(f"{path}: expected a pickled networkx.Graph, got {type(g).__name__}")
    node_attrs = getattr(g, "_node", None)
    adj = getattr(g, "_adj", None)
    if not isinstance(node_attrs, dict) or not isinstance(adj, dict):
        raise DataError(f"{path}: graph has no node/adjacency tables")
    out = nx.Graph()
    out.add_nodes_from((int(n), dict(a)) for n, a in node_attrs.items())
    out.add_edges_from((int(u), int(v)) for u, nbrs in adj.items() for v in nbrs)
    return out


def read_points(path: Path, dataset: str) -> dict[int, np.ndarray]:
    try:
        rows = np.loadtxt(path, delimiter="\t", ndmin=2)
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable points file ({exc})") from None
    if rows.shape[1] != 4:
        raise DataError(f"{path}: expected 4 tab-separated columns (index x y z), got {rows.shape[1]}")
    sim = layout.mesh_to_sim(rows[:, 1:], dataset)
    return {int(i): sim[k] for k, i in enumerate(rows[:, 0])}
