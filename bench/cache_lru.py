"""ByteLRU get / put cost (µs), optionally against another implementation of saavn_common/cache.py.

    .venv/bin/python bench/cache_lru.py [--against OLD_CACHE_PY]
    # e.g. the hand-written one: git show 4501aef~1:saavn_common/cache.py > /tmp/old_cache.py
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine_info import describe  # noqa: E402

from saavn_common.cache import ByteLRU  # noqa: E402


def bench(cls, entries: int = 2000) -> tuple[float, float]:
    c = cls(64 << 20)
    vals = [np.zeros(2048, np.float32) for _ in range(entries)]
    for i, v in enumerate(vals):
        c.put(i, v)
    t = time.perf_counter()
    for _ in range(50):
        for i in range(entries):
            c.get(i)
    get = (time.perf_counter() - t) / (50 * entries)
    t = time.perf_counter()
    for r in range(20):            # new keys: every put past the budget evicts
        for i in range(entries):
            c.put((r, i), vals[i])
    put = (time.perf_counter() - t) / (20 * entries)
    return get * 1e6, put * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", default=None, help="another cache.py defining ByteLRU")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    impls = {"this tree": ByteLRU}
    if a.against:
        spec = importlib.util.spec_from_file_location("other_cache", a.against)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        impls[a.against] = mod.ByteLRU
    print(describe())
    for name, cls in impls.items():
        runs = [bench(cls) for _ in range(a.repeats)]
        print(f"{name}: get {statistics.median(r[0] for r in runs):.2f} µs, put (with eviction) "
              f"{statistics.median(r[1] for r in runs):.2f} µs (median of {a.repeats})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
