"""2D layouts for the graph views, in numpy (no networkx): spring, positions, sequence.

All layouts return (n, 2) coordinates in a unit-ish box centred on 0, so
the views can scale them to their own pixel size. They are deterministic
(seeded), so a test and a screenshot see the same picture every time.
"""

from __future__ import annotations

import numpy as np


def spring_layout(n: int, edges: np.ndarray, weights: np.ndarray | None = None, iterations: int = 300,
                  init: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """Fruchterman-Reingold: edges pull (stronger for larger `weights`), every pair pushes.

    O(n^2) per iteration, which is fine for the few hundred nodes a view can
    show legibly. `init` (n, 2) seeds the positions (e.g. a sequence order).
    """
    if n == 0:
        return np.zeros((0, 2))
    if n == 1:
        return np.zeros((1, 2))
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.5, 0.5, (n, 2)) if init is None else np.asarray(init, float).copy()
    pos += rng.normal(0, 1e-3, pos.shape)
    edges = np.asarray(edges, int).reshape(-1, 2)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, float)
    if len(w):
        w = w / max(w.max(), 1e-12)
    k = 1.0 / np.sqrt(n)
    t = 0.1
    a, b = (edges[:, 0], edges[:, 1]) if len(edges) else (None, None)
    for it in range(iterations):
        dx = pos[:, 0:1] - pos[:, 0]
        dy = pos[:, 1:2] - pos[:, 1]
        inv = (k * k) / np.maximum(dx * dx + dy * dy, 1e-8)  # repulsion k^2 / dist, along the unit vector
        disp = np.stack([(dx * inv).sum(axis=1), (dy * inv).sum(axis=1)], 1)
        if a is not None:
            de = pos[a] - pos[b]
            le = np.maximum(np.hypot(de[:, 0], de[:, 1]), 1e-4)
            f = de * (le / k * (0.3 + w))[:, None]
            for c in (0, 1):
                disp[:, c] -= np.bincount(a, f[:, c], minlength=n)
                disp[:, c] += np.bincount(b, f[:, c], minlength=n)
        disp -= 0.02 * pos  # weak gravity keeps components together
        ln = np.maximum(np.linalg.norm(disp, axis=1, keepdims=True), 1e-9)
        pos += disp / ln * np.minimum(ln, t)
        t = max(0.1 * (1 - it / iterations), 0.002)
    return normalise(pos)


def normalise(pos: np.ndarray) -> np.ndarray:
    """Centre on 0 and scale the larger extent to 1 (keeping the aspect ratio)."""
    pos = np.asarray(pos, float)
    if len(pos) == 0:
        return pos.reshape(0, 2)
    pos = pos - (pos.max(axis=0) + pos.min(axis=0)) / 2
    ext = float(np.max(pos.max(axis=0) - pos.min(axis=0)))
    return pos / ext if ext > 1e-12 else pos


def plan_positions(centres: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Camera centres seen from above: projected on the plane orthogonal to `up` (else by PCA)."""
    C = np.asarray(centres, float)
    if len(C) == 0:
        return np.zeros((0, 2))
    X = C - C.mean(axis=0)
    if up is not None and np.linalg.norm(up) > 0:
        u = np.asarray(up, float) / np.linalg.norm(up)
        a = np.linalg.svd(X - np.outer(X @ u, u), full_matrices=False)[2][0] if len(C) > 1 else np.eye(3)[0]
        b = np.cross(u, a)
        return normalise(np.stack([X @ a, X @ b], 1))
    if len(C) < 2:
        return np.zeros((len(C), 2))
    vt = np.linalg.svd(X, full_matrices=False)[2]
    return normalise(X @ vt[:2].T)


def sequence_layout_triplets(triplets: np.ndarray) -> np.ndarray:
    """Triplet (a < b < c) at x = mean index, y = span c - a (wider triplets higher up).

    For an image sequence this reads like a timeline: consecutive triplets
    on the bottom row, wider ones above. Different triplets can share a mean
    and a span ((0, 4, 5) and (1, 2, 6)); those are spread apart along x by
    their middle camera, so no two triplets ever land on the same spot.
    """
    t = np.sort(np.asarray(triplets, int).reshape(-1, 3), axis=1)
    if len(t) == 0:
        return np.zeros((0, 2))
    x = t.mean(axis=1)
    span = t[:, 2] - t[:, 0]
    key = (t.sum(axis=1).astype(np.int64) * (span.max() + 1) + span)
    order = np.lexsort((t[:, 1], key))
    k = key[order]
    first = np.searchsorted(k, k, side="left")
    count = np.searchsorted(k, k, side="right") - first
    rank = np.arange(len(k)) - first
    off = np.empty(len(t))
    off[order] = (rank - (count - 1) / 2.0) * 0.11
    x = x + off
    y = -span.astype(float)  # screen y grows downwards: wider triplets go up
    width = max(x.max() - x.min(), 1.0)
    rows = max(span.max() - 2, 1)
    return np.stack([x / width, 0.45 * y / rows], 1)


def sequence_layout_cameras(n: int) -> np.ndarray:
    """Cameras along a gentle arc in image order: a sequence reads left to right."""
    if n == 0:
        return np.zeros((0, 2))
    s = np.linspace(-0.5, 0.5, n)
    return np.stack([s, 0.15 * np.cos(np.pi * s)], 1)
