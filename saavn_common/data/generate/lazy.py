"""On-demand RIRs for trees generated with ``--rirs lazy``.

The acoustics of one source give every receiver at once, so a miss computes the whole source batch from the
scene's stored floor plan (``metadata/<dataset>/<scene>/saavn_floorplan.json``), writes each file with a temp
file + rename (concurrent processes on one root only ever see whole files; two that race write identical bytes),
keeps the batch in a small in-memory cache and returns the requested RIR.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ...errors import DataError
from . import acoustics
from .floorplan import FloorPlan
from .writer import load_floorplan, read_rir, rir_path, write_rirs


class LazyRirSynthesizer:
    def __init__(self, root: str | Path, dataset: str, cache_sources: int = 8) -> None:
        self.root = Path(root)
        self.dataset = dataset
        self._plans: dict[str, tuple[FloorPlan, dict]] = {}
        self._batches: OrderedDict[tuple[str, int], dict] = OrderedDict()
        self._cache_sources = cache_sources
        self._lock = threading.Lock()
        self.computed_sources = 0   # how many source batches this instance simulated

    def _plan(self, scene: str) -> tuple[FloorPlan, dict]:
        if scene not in self._plans:
            try:
                self._plans[scene] = load_floorplan(self.root, self.dataset, scene)
            except (OSError, ValueError, KeyError) as exc:
                raise DataError(f"{self.root}/metadata/{self.dataset}/{scene}: no usable saavn floor plan ({exc})") from None
        return self._plans[scene]

    def synthesize(self, scene: str, receiver: int, source: int, azimuth: int) -> np.ndarray:
        """float32 (T, 2) RIR for (receiver, source) at RIR folder ``azimuth``; written into the tree on a miss."""
        azimuth = int(azimuth) % 360
        key = (scene, int(source))
        with self._lock:
            batch = self._batches.get(key)
            if batch is not None:
                self._batches.move_to_end(key)
                return batch[(int(receiver), azimuth)].copy()
            path = rir_path(self.root, self.dataset, scene, azimuth, receiver, source)
            if path.exists():   # another worker got there first
                try:
                    return read_rir(path)
                except (OSError, ValueError):
                    pass
            plan, meta = self._plan(scene)
            n = len(plan.nodes)
            if not (0 <= receiver < n and 0 <= source < n) or azimuth not in (0, 90, 180, 270):
                raise DataError(f"{scene}: no RIR for receiver {receiver}, source {source}, azimuth {azimuth}")
            params = meta["acoustics"]
            batch = acoustics.simulate_source(plan, int(source), params["sample_rate"], params["ism_order"],
                                              late_seed=params["late_seed"])
            write_rirs(self.root, self.dataset, scene, int(source), batch, params["sample_rate"])
            self.computed_sources += 1
            self._batches[key] = batch
            while len(self._batches) > self._cache_sources:
                self._batches.popitem(last=False)
            return batch[(int(receiver), azimuth)].copy()
