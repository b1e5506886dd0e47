"""Projections of batches of symmetric 9x9 triplet matrices onto the paper's constraint sets.

Each function maps Z (m, 9, 9) to the nearest (or a near) matrix of the set,
with one batched eigendecomposition for the whole batch.
"""

from __future__ import annotations

import numpy as np


def _sym(Z: np.ndarray) -> np.ndarray:
    return 0.5 * (Z + np.swapaxes(Z, -1, -2))


def project_rank(Z: np.ndarray, rank: int) -> np.ndarray:
    """Keep the `rank` eigenvalues of largest magnitude (the best symmetric rank-r approximation)."""
    w, V = np.linalg.eigh(_sym(Z))
    keep = np.argsort(-np.abs(w), axis=-1)[..., :rank]
    wk = np.take_along_axis(w, keep, axis=-1)
    Vk = np.take_along_axis(V, keep[..., None, :], axis=-1)
    return (Vk * wk[..., None, :]) @ np.swapaxes(Vk, -1, -2)


def project_signature(Z: np.ndarray, n_pos: int, n_neg: int) -> np.ndarray:
    """Keep the n_pos largest positive and the n_neg most negative eigenvalues.

    The nearest symmetric matrix with at most n_pos positive and n_neg
    negative eigenvalues: a consistent n-view F has exactly 3 and 3 (2 and 2
    when collinear), and plain rank truncation can keep 4 of one sign.
    """
    w, V = np.linalg.eigh(_sym(Z))  # ascending
    keep = np.concatenate([np.arange(n_neg), np.arange(w.shape[-1] - n_pos, w.shape[-1])])
    wk = w[..., keep]
    wk = np.where(np.arange(len(keep)) < n_neg, np.minimum(wk, 0.0), np.maximum(wk, 0.0))
    Vk = V[..., keep]
    return (Vk * wk[..., None, :]) @ np.swapaxes(Vk, -1, -2)


def project_paired(Z: np.ndarray, n_pairs: int) -> np.ndarray:
    """Essential spectrum: pair the k-th largest positive eigenvalue with the k-th most
    negative one, set both to +/- their mean magnitude, and drop the rest.

    n_pairs = 3 gives the GESFM set (rank 6, l_i = -l_{7-i}); n_pairs = 2 gives
    the collinear R4 set of Theorem 1 (l1 = -l4, l2 = -l3).
    """
    w, V = np.linalg.eigh(_sym(Z))  # ascending
    k = np.arange(n_pairs)
    pos, neg = w[..., -1 - k], w[..., k]
    mu = np.maximum(0.5 * (pos - neg), 0.0)
    Xp, Yn = V[..., -1 - k], V[..., k]
    return (Xp * mu[..., None, :]) @ np.swapaxes(Xp, -1, -2) - (Yn * mu[..., None, :]) @ np.swapaxes(Yn, -1, -2)


def project_essential_blocks(B: np.ndarray) -> np.ndarray:
    """Each 3x3 block to the nearest essential matrix (singular values s, s, 0)."""
    U, s, Vt = np.linalg.svd(B)
    m = 0.5 * (s[..., 0] + s[..., 1])
    return (U[..., :, :2] * m[..., None, None]) @ Vt[..., :2, :]


PROJECTIONS = {
    "rank6": lambda Z: project_rank(Z, 6),
    "rank4": lambda Z: project_rank(Z, 4),
    "signature33": lambda Z: project_signature(Z, 3, 3),
    "signature22": lambda Z: project_signature(Z, 2, 2),
    "essential6": lambda Z: project_paired(Z, 3),
    "essential4": lambda Z: project_paired(Z, 2),
}
