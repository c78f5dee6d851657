"""ByteLRU keeps its byte budget, evicts least recently used first and counts hits and misses."""

from __future__ import annotations

import numpy as np

from saavn_common.cache import ByteLRU


def arr(kb: int) -> np.ndarray:
    return np.zeros(kb * 1024, np.uint8)


def test_evicts_least_recently_used_entries_to_stay_within_its_bytes():
    c = ByteLRU(3 * 1024)
    for k in "abc":
        c.put(k, arr(1))
    assert c.get("a") is not None          # a is now the most recent
    c.put("d", arr(1))                      # over budget: b (least recent) goes
    assert c.get("b") is None and c.get("c") is not None and c.get("d") is not None
    assert c.nbytes == 3 * 1024 and len(c) == 3
    c.put("e", arr(2))                      # needs two slots: the two least recent (a, c) go
    assert {k for k in "acde" if c.get(k) is not None} == {"d", "e"} and c.nbytes == 3 * 1024


def test_replacing_a_key_reweighs_it_and_an_entry_over_the_budget_is_not_kept():
    c = ByteLRU(4 * 1024)
    c.put("a", arr(1))
    c.put("a", arr(3))
    assert c.nbytes == 3 * 1024 and len(c) == 1
    c.put("big", arr(5))
    assert c.get("big") is None and c.get("a") is not None


def test_hits_misses_and_get_or_compute_computes_once():
    c = ByteLRU(1 << 20)
    calls = []
    for _ in range(3):
        c.get_or_compute(("rir", 1), lambda: calls.append(1) or arr(1))
    assert len(calls) == 1 and (c.hits, c.misses) == (2, 1)
