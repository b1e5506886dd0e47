"""Triplets as the nodes of a graph: two are neighbours when they share a pair of cameras.

The cover connects its triplets through this graph, and stitching walks it.
"""

from __future__ import annotations

import numpy as np


def triplet_keys(triplets: np.ndarray, n: int) -> np.ndarray:
    """One int64 per sorted triplet of ids below n: for membership tests and lookups between triplet lists."""
    t = np.asarray(triplets, np.int64).reshape(-1, 3)
    return (t[:, 0] * n + t[:, 1]) * n + t[:, 2]


def triplets_in(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """(len(a),) bool: whether each sorted triplet of a is also one of b (sorted too), ids below n."""
    return np.isin(triplet_keys(a, n), triplet_keys(b, n))


def triplet_adjacency(triplets: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges (u, v) between triplets that share a pair (two cameras).

    For a pair in k triplets, each is joined to that pair's first triplet and
    to the next one (a star plus a chain), which keeps the graph connected in
    the same way as all k(k-1)/2 edges but with O(k) of them.
    """
    t = np.sort(triplets, axis=1)
    m = len(t)
    keys = np.concatenate([t[:, 0] * n + t[:, 1], t[:, 0] * n + t[:, 2], t[:, 1] * n + t[:, 2]])
    owner = np.tile(np.arange(m), 3)
    order = np.lexsort((owner, keys))
    k, o = keys[order], owner[order]
    same = k[1:] == k[:-1]
    chain_u, chain_v = o[:-1][same], o[1:][same]
    first = np.searchsorted(k, k, side="left")
    star = first != np.arange(len(k))
    star_u, star_v = o[first][star], o[star]
    u = np.concatenate([chain_u, star_u])
    v = np.concatenate([chain_v, star_v])
    e = np.unique(np.sort(np.stack([u, v], 1), axis=1), axis=0) if len(u) else np.zeros((0, 2), int)
    return e[:, 0], e[:, 1]


def triplets_sharing_a_pair(triplets: np.ndarray) -> np.ndarray:
    """(E, 2) every pair u < v of triplets that share two cameras: the full neighbour relation.

    What a view draws and highlights. `triplet_adjacency` keeps O(k) of the
    k(k-1)/2 edges of a pair in k triplets, which is all a walk needs.
    """
    t = np.sort(np.asarray(triplets, int).reshape(-1, 3), axis=1)
    if len(t) < 2:
        return np.zeros((0, 2), int)
    n = int(t.max()) + 1
    keys = np.concatenate([t[:, 0] * n + t[:, 1], t[:, 0] * n + t[:, 2], t[:, 1] * n + t[:, 2]])
    owner = np.tile(np.arange(len(t)), 3)
    order = np.lexsort((owner, keys))
    k, o = keys[order], owner[order]
    group_end = np.searchsorted(k, k, side="right")
    later = group_end - np.arange(len(k)) - 1  # members after each one in its group
    u = np.repeat(np.arange(len(k)), later)
    v = u + 1 + np.arange(len(u)) - np.repeat(np.cumsum(later) - later, later)
    e = np.stack([o[u], o[v]], 1)
    return np.unique(np.sort(e, axis=1), axis=0) if len(e) else np.zeros((0, 2), int)
