"""On-demand RIRs for trees generated with ``--rirs lazy``.

The acoustics of one source give every receiver at once, so a miss computes the whole source batch from the
scene's stored floor plan (``metadata/<dataset>/<scene>/saavn_floorplan.json``), writes each file with a temp
file + rename (concurrent processes on one root only ever see whole files; two that race write identical bytes),
keeps the batch in a small in-memory cache and returns the requested RIR. A batch writes its marker file
(:func:`writer.batch_marker`) last, so "the marker exists" means "the whole batch is on disk".

:class:`SynthesisPool` does the same work in a background process, so that environments on a lazy tree never wait
for it: they ask whether a source is ready (a file check), and a miss only queues the source.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path

import numpy as np

from ...errors import DataError
from . import acoustics
from .floorplan import FloorPlan
from .writer import batch_marker, load_floorplan, read_rir, rir_path, write_rirs

log = logging.getLogger(__name__)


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

    def num_nodes(self, scene: str) -> int:
        return len(self._plan(scene)[0].nodes)

    def batch_done(self, scene: str, source: int) -> bool:
        """The whole batch of ``source`` is on disk (its marker file, written last, exists)."""
        r, az = batch_marker(self.num_nodes(scene))
        return rir_path(self.root, self.dataset, scene, az, r, source).exists()

    def compute_batch(self, scene: str, source: int) -> dict:
        """Simulate and write one source's batch (whether or not it is on disk already); returns it."""
        plan, meta = self._plan(scene)
        params = meta["acoustics"]
        batch = acoustics.batch_from_params(plan, int(source), params)
        write_rirs(self.root, self.dataset, scene, int(source), batch, params["sample_rate"],
                   params.get("rir_format", "f32"))
        self.computed_sources += 1
        return batch

    def synthesize(self, scene: str, receiver: int, source: int, azimuth: int) -> np.ndarray:
        """float32 (T, 2) RIR for (receiver, source) at RIR folder ``azimuth``; written into the tree on a miss."""
        azimuth = int(azimuth) % 360
        key = (scene, int(source))
        with self._lock:
            batch = self._batches.get(key)
            if batch is not None:
                self._batches.move_to_end(key)
                return _as_read(batch[(int(receiver), azimuth)], self._plan(scene)[1])
            path = rir_path(self.root, self.dataset, scene, azimuth, receiver, source)
            if path.exists():   # another worker got there first
                try:
                    return read_rir(path)
                except (OSError, ValueError):
                    pass
            n = self.num_nodes(scene)
            if not (0 <= receiver < n and 0 <= source < n) or azimuth not in (0, 90, 180, 270):
                raise DataError(f"{scene}: no RIR for receiver {receiver}, source {source}, azimuth {azimuth}")
            batch = self.compute_batch(scene, int(source))
            self._batches[key] = batch
            while len(self._batches) > self._cache_sources:
                self._batches.popitem(last=False)
            return _as_read(batch[(int(receiver), azimuth)], self._plan(scene)[1])


def _as_read(rir: np.ndarray, meta: dict) -> np.ndarray:
    """The RIR as the loader would read it back from the file just written (a compact file is lossy), so a
    synthesised miss and a later read of the same file give the same observation."""
    if meta["acoustics"].get("rir_format", "f32") == "ulaw":
        from ..rirfile import ulaw_decode, ulaw_encode

        return ulaw_decode(*ulaw_encode(rir))
    return rir.copy()


# ---- background synthesis -------------------------------------------------------------------------------------
def _read_requests(stream, inbox: "queue.Queue") -> None:
    """Child thread: one JSON message per line from the parent; EOF (the parent is gone) ends the pool."""
    for line in stream:
        try:
            inbox.put(json.loads(line))
        except ValueError:
            continue
    inbox.put(["q"])


def _take_warm(path: str) -> list[tuple[str, int]]:
    try:
        with open(path) as fh:
            return [(str(s), int(n)) for s, n in json.load(fh)]
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)


def pool_main(root: str, dataset: str, warm_file: str) -> None:
    """The pool process: newest requests first (bounded), else the next not-yet-done source of the warm-up order."""
    try:
        os.nice(5)   # below the environments it feeds
    except OSError:
        pass
    synth = LazyRirSynthesizer(root, dataset, cache_sources=0)
    inbox: queue.Queue = queue.Queue()
    threading.Thread(target=_read_requests, args=(sys.stdin, inbox), daemon=True).start()
    demand: OrderedDict[tuple[str, int], None] = OrderedDict()
    warm = deque(_take_warm(warm_file))
    done: set[tuple[str, int]] = set()
    while True:
        block = not demand and not warm
        try:
            while True:
                msg = inbox.get(timeout=1.0) if block else inbox.get_nowait()
                block = False
                if msg[0] == "q":
                    return
                if msg[0] == "w":
                    warm.extend(_take_warm(msg[1]))
                elif msg[0] == "r":
                    key = (str(msg[1]), int(msg[2]))
                    demand.pop(key, None)
                    demand[key] = None
                    while len(demand) > SynthesisPool.DEMAND_MAX:
                        demand.popitem(last=False)
        except queue.Empty:
            pass
        if demand:
            key = demand.popitem(last=True)[0]
        elif warm:
            key = warm.popleft()
        else:
            continue
        if key in done:
            continue
        try:
            if not synth.batch_done(*key):
                synth.compute_batch(*key)
        except Exception as exc:  # keep serving the other sources; the environment falls back to in-process synthesis
            log.warning("background RIR synthesis of %s failed: %r", key, exc)
        done.add(key)


class SynthesisPool:
    """One background process filling a lazy tree: ``request`` queues a source (never blocks; the newest
    ``DEMAND_MAX`` requests are kept), and between requests it works through a warm-up order (e.g. the goal nodes
    of the training split first, then every node of its scenes).

    The process is ``python -m saavn_common.data.generate.lazy`` fed over a pipe (not multiprocessing: spawning
    re-imports the caller's main module, forking a process with threads is unsafe); it exits when the pipe closes,
    i.e. with the process that started it."""

    DEMAND_MAX = 256

    def __init__(self, root: str | Path, dataset: str, warm: list[tuple[str, int]] = ()) -> None:
        pkg_parent = str(Path(__file__).resolve().parents[3])   # importable however the caller found saavn_common
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [pkg_parent, os.environ.get("PYTHONPATH")]))}
        self._proc = subprocess.Popen([sys.executable, "-m", "saavn_common.data.generate.lazy", str(root), dataset,
                                       _warm_file(warm)], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                      close_fds=True, env=env)
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)   # a full pipe drops a request instead of stalling the step
        self.requested = 0
        self.dropped = 0

    def _send(self, msg: list) -> bool:
        data = (json.dumps(msg) + "\n").encode()   # < PIPE_BUF: written whole or not at all
        try:
            os.write(self._fd, data)
            return True
        except (BlockingIOError, BrokenPipeError, OSError):
            return False

    def request(self, scene: str, source: int) -> None:
        if self._send(["r", scene, int(source)]):
            self.requested += 1
        else:
            self.dropped += 1

    def warm(self, order: list[tuple[str, int]]) -> None:
        path = _warm_file(order)
        if not self._send(["w", path]):
            with contextlib.suppress(OSError):
                os.unlink(path)

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self, timeout: float = 5.0) -> None:
        if self._proc.poll() is None:
            self._send(["q"])
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                self._proc.wait(timeout)


def _warm_file(order) -> str:
    fd, path = tempfile.mkstemp(prefix="saavn-rir-warm-", suffix=".json")
    with os.fdopen(fd, "w") as fh:
        json.dump([[str(s), int(n)] for s, n in order], fh)
    return path


def wait_until(pred, timeout: float, poll: float = 0.02) -> bool:
    """Poll ``pred()`` until true or ``timeout`` seconds passed."""
    end = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(poll)


if __name__ == "__main__":   # the pool process (see SynthesisPool)
    logging.basicConfig(level=logging.WARNING, format="saavn-rir-pool: %(message)s")
    pool_main(sys.argv[1], sys.argv[2], sys.argv[3])
