"""Optional on-disk index of RIR spectra at their overlap-save lengths (``saavn env rir-index``).

A fresh attacker (pose, category) costs the renderer one rfft of its RIR (plus the loader's WAV read) before the
convolution; with this index the spectrum is a memory-mapped view instead: the exact complex64 array the renderer
would compute (same function, same call), so observations are bit-identical with or without it.

One file per scene, ``<data root>/rir_spectra/<dataset>/<scene>.rirspec``:

- a 4096-byte header: ``MAGIC``, a little-endian uint32 length, then JSON (format, scene, sample rate, node count,
  a digest of the node list and of the tree's manifest, slot size);
- a table of uint32 ``[state, rir_len, crc32, 0]`` per key ``(azimuth/90, receiver row, source row)``:
  state 0 = not filled yet, 1 = filled, 2 = silent RIR;
- page-aligned slots of ``slot_bins`` complex64 each, holding the (2, N/2+1) spectrum of that key's plan.

The file is created (and, unless lazy, filled) in a temp file and renamed into place, so a reader sees no index
or a whole one. It is sparse: slots never written take no disk. Environments open it read-write when they may and
fill missing slots as they meet them, data first and the state word last, so a concurrent reader on the same
machine sees an empty slot (and computes the spectrum itself) or a complete one; two workers filling one slot write
identical bytes. A crash mid-fill leaves the state 0; a power loss can tear a page, which ``--verify`` finds by the
per-slot CRC and clears.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import zlib
from pathlib import Path

import numpy as np

from ..atomic import remove_stale_temps
from ..errors import DataError
from .audio import _smooth_len, conv_plan, rir_spectrum

log = logging.getLogger(__name__)

MAGIC = b"SAAVNRS1"
FORMAT = 1
HEADER = 4096
AZIMUTHS = (0, 90, 180, 270)
EMPTY, FILLED, SILENT = 0, 1, 2
SUFFIX = ".rirspec"


def index_dir(root: str | Path, dataset: str) -> Path:
    return Path(root) / "rir_spectra" / dataset


def tree_digest(root: str | Path) -> str:
    """sha256 of the tree's manifest (empty for a tree without one): a rebuilt tree invalidates its index."""
    p = Path(root) / "manifest.json"
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.is_file() else ""


def nodes_digest(nodes: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(nodes, np.int64).tobytes()).hexdigest()[:16]


def _align(n: int, a: int = 4096) -> int:
    return -(-n // a) * a


def max_rir_len(rir_dir: Path, sample_rate: int) -> int:
    """Upper bound on the scene's RIR lengths (≤ sr): the frames of its largest file, from the header alone (any
    encoding the loader reads: float32, int16, the compact µ-law form)."""
    from ..data.rirfile import wav_frames

    biggest, path = 0, None
    if rir_dir.is_dir():
        for az in rir_dir.iterdir():
            if not az.is_dir():
                continue
            for e in os.scandir(az):
                if e.name.endswith(".wav") and e.stat().st_size > biggest:
                    biggest, path = e.stat().st_size, e.path
    if path is None:
        return sample_rate
    try:
        return min(sample_rate, wav_frames(path))
    except (ValueError, OSError, EOFError):
        return min(sample_rate, biggest // 2)  # µ-law stereo is the smallest frame: an over-estimate, never short



class SceneSpectra:
    """One scene's memory-mapped spectra file."""

    def __init__(self, path: Path, meta: dict, mm: np.memmap, fd: int | None) -> None:
        self.path, self.meta, self.mm, self.fd = path, meta, mm, fd
        self.writable = fd is not None
        self.n = int(meta["nodes"])
        self.slot_bins = int(meta["slot_bins"])
        self.sr = int(meta["sample_rate"])
        keys = 4 * self.n * self.n
        self.table_off = HEADER
        self.slot_off = _align(HEADER + keys * 16)
        self.table = mm[HEADER: HEADER + keys * 16].view(np.uint32).reshape(keys, 4)
        self.slots = mm[self.slot_off: self.slot_off + keys * self.slot_bins * 8].view(np.complex64).reshape(
            keys, self.slot_bins)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    @staticmethod
    def layout_bytes(n_nodes: int, slot_bins: int) -> int:
        keys = 4 * n_nodes * n_nodes
        return _align(HEADER + keys * 16) + keys * slot_bins * 8

    @classmethod
    def open(cls, path: Path, writable: bool) -> "SceneSpectra":
        with open(path, "rb") as fh:
            head = fh.read(HEADER)
        if len(head) < HEADER or head[:8] != MAGIC:
            raise DataError(f"{path}: not a RIR spectra index (bad magic)")
        (jlen,) = struct.unpack_from("<I", head, 8)
        try:
            meta = json.loads(head[12: 12 + jlen])
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise DataError(f"{path}: unreadable RIR spectra index header") from None
        if meta.get("format") != FORMAT:
            raise DataError(f"{path}: RIR spectra index format {meta.get('format')}, this code reads {FORMAT}")
        size = cls.layout_bytes(int(meta["nodes"]), int(meta["slot_bins"]))
        if path.stat().st_size != size:
            raise DataError(f"{path}: size {path.stat().st_size} B, the header says {size} B (truncated?)")
        # read through a read-only map, write with pwrite: a store into a shared map can make the kernel allocate
        # whole (large) folios, filling the holes, and a stray store could never corrupt the index
        mm = np.memmap(path, np.uint8, "r", shape=(size,))
        return cls(path, meta, mm, os.open(path, os.O_RDWR) if writable else None)

    @classmethod
    def create(cls, path: Path, meta: dict) -> Path:
        """Write an empty (sparse) index to a temp file next to ``path``; returns the temp path (rename it)."""
        blob = json.dumps(meta, sort_keys=True).encode()
        if 12 + len(blob) > HEADER:
            raise DataError(f"{path}: index header too long ({len(blob)} B)")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            fh.write(MAGIC + struct.pack("<I", len(blob)) + blob)
            fh.truncate(cls.layout_bytes(int(meta["nodes"]), int(meta["slot_bins"])))
        os.chmod(tmp, 0o644)
        return tmp

    # --- slots ------------------------------------------------------------------------------------------------
    def key(self, scene, receiver: int, source: int, azimuth: int) -> int | None:
        if azimuth % 90:
            return None
        try:
            r, s = scene.node_index(receiver), scene.node_index(source)
        except KeyError:
            return None
        return ((azimuth % 360) // 90 * self.n + r) * self.n + s

    def get(self, i: int):
        """(spec view, plan), SILENT, or None when the slot is not filled."""
        state, length = int(self.table[i, 0]), int(self.table[i, 1])
        if state == FILLED:
            plan = conv_plan(self.sr, length)
            k = plan[2] // 2 + 1
            return self.slots[i, : 2 * k].reshape(2, k), plan
        return SILENT if state == SILENT else None

    def put(self, i: int, rir_len: int, spec: np.ndarray | None) -> bool:
        """Fill slot ``i``: the data, then CRC and length, then the state word last. False if it does not fit."""
        if self.fd is None or self.table[i, 0] != EMPTY:
            return False
        entry = self.table_off + 16 * i
        if spec is None:
            os.pwrite(self.fd, struct.pack("<I", SILENT), entry)
            return True
        data = np.ascontiguousarray(spec, np.complex64).reshape(-1)
        if data.size > self.slot_bins:
            return False
        raw = data.view(np.uint8)
        os.pwrite(self.fd, raw, self.slot_off + i * self.slot_bins * 8)
        os.pwrite(self.fd, struct.pack("<II", rir_len, zlib.crc32(raw)), entry + 4)
        os.pwrite(self.fd, struct.pack("<I", FILLED), entry)
        return True

    def verify(self) -> tuple[int, int]:
        """(filled slots checked, bad slots cleared) by their CRC."""
        checked = bad = 0
        for i in np.flatnonzero(self.table[:, 0] == FILLED):
            plan = conv_plan(self.sr, int(self.table[i, 1]))
            size = 2 * (plan[2] // 2 + 1)
            checked += 1
            if size > self.slot_bins or zlib.crc32(self.slots[i, :size].view(np.uint8)) != int(self.table[i, 2]):
                bad += 1
                if self.fd is not None:
                    os.pwrite(self.fd, struct.pack("<I", EMPTY), self.table_off + 16 * int(i))
        return checked, bad

    def flush(self) -> None:
        if self.fd is not None:
            os.fsync(self.fd)


class RirSpectraIndex:
    """The spectra files of one data root and dataset, opened per scene on first use (what the renderer holds)."""

    def __init__(self, directory: str | Path, sample_rate: int, digest: str) -> None:
        self.dir = Path(directory)
        self.sr = int(sample_rate)
        self.digest = digest
        self._scenes: dict[str, SceneSpectra | None] = {}
        self.stats = {"hits": 0, "filled": 0}

    @classmethod
    def for_data(cls, data) -> "RirSpectraIndex | None":
        """The index of a SoundSpacesData root, or None when ``saavn env rir-index`` has not been run there."""
        root = getattr(data, "root", None)
        if root is None:
            return None
        d = index_dir(root, data.dataset)
        if not d.is_dir():
            return None
        return cls(d, data.sample_rate, tree_digest(root))

    def scene(self, name: str, scene) -> SceneSpectra | None:
        if name in self._scenes:
            return self._scenes[name]
        path = self.dir / f"{name}{SUFFIX}"
        got = None
        if path.is_file():
            try:
                got = SceneSpectra.open(path, os.access(path, os.W_OK))
            except (DataError, OSError, ValueError) as exc:
                log.warning("RIR spectra index ignored: %s", exc)
            else:
                m = got.meta
                why = ("sample rate" if int(m["sample_rate"]) != self.sr else
                       "tree manifest" if m.get("tree") != self.digest else
                       "node list" if m.get("nodes_sha") != nodes_digest(scene.nodes) else "")
                if why:
                    log.warning("RIR spectra index %s ignored: its %s differs from the tree's (re-run saavn env "
                                "rir-index)", path, why)
                    got = None
        self._scenes[name] = got
        return got

    def lookup(self, name: str, scene, receiver: int, source: int, azimuth: int):
        """(spec, plan), SILENT or None (not indexed: compute it, then :meth:`store`)."""
        sc = self.scene(name, scene)
        if sc is None:
            return None
        i = sc.key(scene, receiver, source, azimuth)
        got = None if i is None else sc.get(i)
        if got is not None:
            self.stats["hits"] += 1
        return got

    def store(self, name: str, scene, receiver: int, source: int, azimuth: int, rir_len: int,
              spec: np.ndarray | None) -> None:
        sc = self._scenes.get(name)
        if sc is None or not sc.writable:
            return
        i = sc.key(scene, receiver, source, azimuth)
        if i is not None and sc.put(i, rir_len, spec):
            self.stats["filled"] += 1


def scene_meta(name: str, scene, sample_rate: int, digest: str, max_len: int) -> dict:
    n_max = _smooth_len(sample_rate + max(1, max_len) - 1)  # no plan for a shorter RIR transforms longer
    slot_bins = _align(2 * (n_max // 2 + 1), 512)  # a whole number of pages per slot
    return {"format": FORMAT, "scene": name, "sample_rate": int(sample_rate), "nodes": int(len(scene.nodes)),
            "nodes_sha": nodes_digest(scene.nodes), "tree": digest, "max_rir_len": int(max_len),
            "slot_bins": int(slot_bins)}


def build(data, scenes: list[str] | None = None, fill: bool = True, progress=None) -> list[dict]:
    """Create each scene's index (filled unless ``fill`` is False) in a temp file, then rename it into place.

    Returns one report per scene: path, slots, filled, silent, apparent and on-disk bytes.
    """
    from ..data import layout

    out_dir = index_dir(data.root, data.dataset)
    out_dir.mkdir(parents=True, exist_ok=True)
    digest = tree_digest(data.root)
    sr = int(data.sample_rate)
    reports = []
    for name in scenes or data.scene_names:
        scene = data.scene(name)
        path = out_dir / f"{name}{SUFFIX}"
        remove_stale_temps(out_dir, (path.name,))
        max_len = max_rir_len(layout.rir_dir(data.root, data.dataset, name), sr)
        meta = scene_meta(name, scene, sr, digest, max_len)
        tmp = SceneSpectra.create(path, meta)
        try:
            sc = SceneSpectra.open(tmp, True)
            filled = silent = 0
            if fill:
                nodes = [int(x) for x in scene.nodes]
                for az in AZIMUTHS:
                    for r in nodes:
                        for s in nodes:
                            rir = np.asarray(scene.rir(r, s, az), np.float32)[:sr]
                            h = rir_spectrum(rir, sr)
                            sc.put(sc.key(scene, r, s, az), rir.shape[0], None if h is None else h[0])
                            filled += h is not None
                            silent += h is None
                    if progress:
                        progress(name, az)
            sc.flush()
            sc.close()
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        st = path.stat()
        reports.append({"scene": name, "path": str(path), "slots": 4 * len(scene.nodes) ** 2, "filled": filled,
                        "silent": silent, "apparent_bytes": st.st_size, "disk_bytes": st.st_blocks * 512})
    return reports


def verify(root: str | Path, dataset: str) -> list[dict]:
    d = index_dir(root, dataset)
    if not d.is_dir():
        raise DataError(f"{d}: no RIR spectra index (run saavn env rir-index first)")
    out = []
    for path in sorted(d.glob(f"*{SUFFIX}")):
        sc = SceneSpectra.open(path, os.access(path, os.W_OK))
        checked, bad = sc.verify()
        sc.flush()
        sc.close()
        out.append({"scene": sc.meta["scene"], "checked": checked, "bad_cleared": bad,
                    "disk_bytes": path.stat().st_blocks * 512})
    return out
