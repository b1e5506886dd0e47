"""Projections of batches of symmetric 9x9 triplet matrices onto the paper's constraint sets.

Each function maps Z (m, 9, 9) to the nearest (or a near) matrix of the set,
with one batched eigendecomposition for the whole batch.
"""

from __future__ import annotations

import numpy as np

from ..geometry import essential_rotations, project_to_so3, skew, vex
from ..nview import triplet_upper_blocks


def _T(M: np.ndarray) -> np.ndarray:
    """The transpose of each matrix of a stack."""
    return np.swapaxes(M, -1, -2)


def _sym(Z: np.ndarray) -> np.ndarray:
    return 0.5 * (Z + _T(Z))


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


_GENERATORS = skew(np.eye(3))  # [e_k]x, k = 0, 1, 2
_PAIRS = ((0, 1), (0, 2), (1, 2))  # the upper blocks ab, ac, bc
# sign patterns of the blocks (ab, ac, bc) up to a global sign, which C -> -C absorbs
_SIGNS = np.array([[1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], dtype=float)


def triplet_rotations(B: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Camera rotations (m, 3, 3, 3) of triplets (a, b, c) with R_a = I, from their upper blocks B (m, 3, 3, 3).

    Each block E_pq ~ R_p [C_p - C_q]x R_q^T gives two candidates for R_p R_q^T,
    a half turn about the baseline apart. Without `reference` the choice
    closes the cycle R_ab R_bc = R_ac best; with reference rotations (m, 3, 3, 3)
    each block takes the candidate nearer to theirs, which holds an iteration
    to the branch it started on. The rotations then spread the closure error
    over the three blocks (one chordal round).
    """
    cand = essential_rotations(B)[0]  # (m, 3, 2, 3, 3)
    r = np.arange(len(B))
    if reference is None:
        ab, ac, bc = cand[:, 0], cand[:, 1], cand[:, 2]
        gap = np.linalg.norm(ab[:, :, None, None] @ bc[:, None, None, :] - ac[:, None, :, None], axis=(-2, -1))
        pick = np.stack(np.unravel_index(gap.reshape(len(B), -1).argmin(axis=1), (2, 2, 2)), axis=1)
    else:
        rel = np.stack([reference[:, p] @ _T(reference[:, q]) for p, q in _PAIRS], axis=1)  # (m, 3, 3, 3)
        pick = np.linalg.norm(cand - rel[:, :, None], axis=(-2, -1)).argmin(axis=2)
    Rab, Rac, Rbc = (cand[r, b, pick[:, b]] for b in range(3))
    Rb = _T(Rab)
    Rc = project_to_so3(_T(Rac) + _T(Rbc) @ Rb)
    Rb = project_to_so3(_T(Rab) + Rbc @ Rc)
    return np.stack([np.repeat(np.eye(3)[None], len(B), 0), Rb, Rc], axis=1)


def triangle_norms(Z: np.ndarray) -> np.ndarray:
    """Block norms (m, 3) of the consistent triplets whose blocks point the way Z's do, up to a scale each.

    With the rotations fixed, R_p^T E_pq R_q = [C_p - C_q]x gives each
    baseline's direction; the three must close (ab + bc = ac), which fixes
    their lengths up to one scale, whatever the norms of Z's blocks.
    """
    B = triplet_upper_blocks(Z)
    R = triplet_rotations(B)
    d = np.stack([vex(_T(R[:, 0]) @ B[:, 0] @ R[:, 1]), vex(_T(R[:, 0]) @ B[:, 1] @ R[:, 2]),
                  vex(_T(R[:, 1]) @ B[:, 2] @ R[:, 2])], axis=1)
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    _, _, vt = np.linalg.svd(np.stack([d[:, 0], -d[:, 1], d[:, 2]], axis=2))  # ab - ac + bc = 0
    return np.abs(vt[:, -1])


def project_consistent_essential(Z: np.ndarray, block_weights: np.ndarray | None = None,
                                 reference: np.ndarray | None = None) -> np.ndarray:
    """GESFM's set (paper eq. 8): triplet matrices of three calibrated cameras, E_pq = R_p [C_p - C_q]x R_q^T.

    This is the set of rank 6 with paired eigenvalues whose X + Y is a block
    rotation; it is parametrised here directly. Rotations come from the
    blocks (`triplet_rotations`), then the centres by linear least squares,
    which is exact for fixed rotations. One scale per triplet ties the norms
    of its three blocks to its baselines; each block keeps its own sign
    (an essential matrix and its negative are the same geometry), chosen
    among the four patterns by the best fit. `block_weights` (m, 3) weigh
    the blocks (ab, ac, bc) in that least squares; `reference` rotations
    pick the rotation branches (see `triplet_rotations`).
    """
    Z = _sym(Z)
    m = len(Z)
    if m == 0:
        return Z
    B = triplet_upper_blocks(Z)
    R = triplet_rotations(B, reference)
    # column k of block pq: vec(R_p [e_k]x R_q^T), since E_pq is linear in C_p - C_q
    W = [(R[:, p, None] @ _GENERATORS @ _T(R[:, q, None])).reshape(m, 3, 9) for p, q in _PAIRS]
    A = np.zeros((m, 3, 9, 6))  # rows: blocks ab, ac, bc; columns: C_b, C_c (C_a = 0)
    A[:, 0, :, 0:3] = -_T(W[0])
    A[:, 1, :, 3:6] = -_T(W[1])
    A[:, 2, :, 0:3] = _T(W[2])
    A[:, 2, :, 3:6] = -_T(W[2])
    z = B.reshape(m, 3, 9)
    wb = np.ones((m, 3)) if block_weights is None else block_weights
    Aw = (A * wb[:, :, None, None]).reshape(m, 27, 6)
    N = _T(Aw) @ A.reshape(m, 27, 6)
    g = (_T(A) @ (z * wb[:, :, None])[..., None])[..., 0]  # (m, 3 blocks, 6): A^T W z split by block
    rhs = np.einsum("sb,mbc->msc", _SIGNS, g)  # (m, 4, 6)
    C = np.linalg.solve(N[:, None], rhs[..., None])[..., 0]
    gain = np.einsum("msc,msc->ms", rhs, C)  # weighted ||fit||^2 of each sign pattern
    best = gain.argmax(axis=1)
    r = np.arange(m)
    fit = (A @ C[r, best][:, None, :, None])[..., 0] * _SIGNS[best][:, :, None]
    fit = fit.reshape(m, 3, 3, 3)
    out = np.zeros_like(Z)
    for blk, (p, q) in enumerate(_PAIRS):
        out[:, 3 * p:3 * p + 3, 3 * q:3 * q + 3] = fit[:, blk]
        out[:, 3 * q:3 * q + 3, 3 * p:3 * p + 3] = np.swapaxes(fit[:, blk], 1, 2)
    return out


PROJECTIONS = {
    "rank6": lambda Z: project_rank(Z, 6),
    "rank4": lambda Z: project_rank(Z, 4),
    "signature33": lambda Z: project_signature(Z, 3, 3),
    "signature22": lambda Z: project_signature(Z, 2, 2),
    "essential6": lambda Z: project_paired(Z, 3),
    "essential4": lambda Z: project_paired(Z, 2),
}
