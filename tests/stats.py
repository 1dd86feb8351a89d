"""Small statistics helpers for the tests (no scipy dependency)."""

from __future__ import annotations

import numpy as np


def ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks, ties sharing their mean rank."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and x[order[j + 1]] == x[order[i]]:
            j += 1
        r[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return r


def spearman_with_time(values) -> float:
    r = ranks(values)
    t = np.arange(len(r), dtype=np.float64)
    if r.std() == 0:
        return 0.0
    return float(np.corrcoef(r, t)[0, 1])
