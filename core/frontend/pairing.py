"""Which image pairs to match: neighbours in the sequence, or all of them.

Indices refer to the natural-sort order of the image names (the ImageSet
order), so "sequential" means "close in the order the frames were shot".
"""

from __future__ import annotations

import numpy as np

PAIRINGS = ("sequential", "exhaustive")


def sequential_pairs(n: int, overlap: int = 10) -> np.ndarray:
    """(P, 2) pairs (i, j), i < j <= i + overlap, sorted."""
    if overlap < 1:
        raise ValueError("overlap must be at least 1")
    d = np.arange(1, min(overlap, max(n - 1, 0)) + 1)
    i = np.concatenate([np.arange(n - k) for k in d]) if len(d) else np.zeros(0, int)
    j = i + np.concatenate([np.full(n - k, k) for k in d]) if len(d) else np.zeros(0, int)
    order = np.lexsort((j, i))
    return np.stack([i[order], j[order]], axis=1).astype(int).reshape(-1, 2)


def exhaustive_pairs(n: int) -> np.ndarray:
    """(n(n-1)/2, 2) all pairs (i, j), i < j, sorted."""
    i, j = np.triu_indices(n, 1)
    return np.stack([i, j], axis=1).astype(int)


def make_pairs(n: int, pairing: str = "sequential", overlap: int = 10) -> np.ndarray:
    if pairing == "sequential":
        return sequential_pairs(n, overlap)
    if pairing == "exhaustive":
        return exhaustive_pairs(n)
    raise ValueError(f"pairing must be one of {', '.join(PAIRINGS)}, not {pairing!r}")
