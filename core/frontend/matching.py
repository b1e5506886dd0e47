"""Nearest-neighbour descriptor matching with Lowe's ratio test and a mutual check: one pure function per pair.

Exact brute force by matrix product: the descriptors are unit vectors
(RootSIFT), so squared distance is 2 - 2 cos. Rows are processed in blocks
to bound memory (a block of 2048 x 8192 float32 is 64 MB).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

_BLOCK = 2048


@dataclass(frozen=True)
class MatchOptions:
    """What a match cache must agree on."""

    ratio: float = 0.8  # Lowe: best distance < ratio * second best
    mutual: bool = True  # keep i->j matches whose j->i nearest neighbour is i

    def fingerprint(self) -> dict:
        return asdict(self)


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def match_descriptors(di: np.ndarray, dj: np.ndarray, options: MatchOptions = MatchOptions()) -> np.ndarray:
    """(m, 2) int indices (into di, dj) of the matches that pass the ratio and mutual tests."""
    if len(di) < 2 or len(dj) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    a, b = _unit(di), _unit(dj)
    ni = len(a)
    best_j = np.empty(ni, dtype=np.int64)
    s1 = np.empty(ni, dtype=np.float32)
    s2 = np.empty(ni, dtype=np.float32)
    col_best = np.full(len(b), -np.inf, dtype=np.float32)
    col_arg = np.zeros(len(b), dtype=np.int64)
    for start in range(0, ni, _BLOCK):
        S = a[start:start + _BLOCK] @ b.T
        rows = np.arange(len(S))
        j = np.argmax(S, axis=1)
        best_j[start:start + len(S)] = j
        s1[start:start + len(S)] = S[rows, j]
        if options.mutual:
            cb = np.argmax(S, axis=0)
            cv = S[cb, np.arange(S.shape[1])]
            better = cv > col_best
            col_best[better] = cv[better]
            col_arg[better] = cb[better] + start
        S[rows, j] = -np.inf
        s2[start:start + len(S)] = np.max(S, axis=1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    keep = d1 < options.ratio * d2
    if options.mutual:
        keep &= col_arg[best_j] == np.arange(ni)
    i = np.flatnonzero(keep)
    return np.stack([i, best_j[i]], axis=1)
