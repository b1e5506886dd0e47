"""Averaging of pairwise bifocal tensors over a triplet cover by ADMM (triplet splitting).

The unknown is the n-view matrix Y (pair blocks, zero diagonal). Each triplet
k holds a 9x9 copy X_k that is projected onto the constraint set, and a scaled
dual G_k. One iteration is one batched eigendecomposition over all triplets:

    X_k = proj(Y_k - G_k)
    Y   = (lam * F_hat + weighted mean_k (X_k + G_k)) / (1 + lam)   per pair block
    G_k = G_k + X_k - Y_k

Settings: GPSFM (F, rank 6), GESFM (E, paired spectrum and essential blocks),
R4-F (rank 4, paper eq. 5) and R4-E (paper eq. 4). A triplet's rank and
signature do not change when its pair blocks are rescaled independently, so
no scale variables are needed: triplets agree through the blocks they share.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix

from .nview import PairBlocks, assemble_triplets, triplet_upper_blocks
from .projections import PROJECTIONS, project_essential_blocks

SETTINGS = {
    # method: (projection, essential blocks)
    "gpsfm": ("rank6", False),
    "gesfm": ("essential6", True),
    "r4f": ("rank4", False),
    "r4e": ("essential4", True),
}


@dataclass(frozen=True)
class AveragingOptions:
    """ADMM settings. `data_weight` is the lambda of the data term relative to a unit ADMM weight.

    Defaults were chosen on real KITTI frames (06, 0-9 and 10-29) and
    synthetic KITTI trajectories with 0.5 px noise: lambda 0.01 (the
    reference code's 0.001 gave equal or worse positions), residual
    balancing of the penalty (it halved the iterations of several runs), and
    a relative tolerance of 1e-5, below which positions stopped improving.
    """

    data_weight: float = 0.01
    max_iterations: int = 500
    min_iterations: int = 5
    tolerance: float = 1e-5  # relative primal and dual residuals
    irls: bool = False  # reweight triplets by 1 / ||X_k - F_hat_k|| against outlier tensors
    irls_every: int = 10
    irls_floor: float = 1e-3
    relaxation: float = 1.0  # over-relaxation alpha in [1, 1.8]
    adaptive_rho: bool = True  # residual balancing of the penalty


@dataclass
class AveragingResult:
    Y: PairBlocks  # averaged blocks (same pairs as the input)
    iterations: int
    converged: bool
    primal: list[float] = field(default_factory=list)
    dual: list[float] = field(default_factory=list)
    weights: np.ndarray | None = None  # final triplet weights
    triplet_residual: np.ndarray | None = None  # ||Y_k - F_hat_k|| / ||F_hat_k||
    triplet_distance: np.ndarray | None = None  # ||X_k - F_hat_k|| / ||F_hat_k||: from the last projection


def _scatter_matrix(tp: np.ndarray, n_pairs: int) -> csr_matrix:
    """Sparse (P, 3m) matrix summing the 3 pair blocks of each triplet into their pairs."""
    m = len(tp)
    return csr_matrix((np.ones(3 * m), (tp.ravel(), np.arange(3 * m))), shape=(n_pairs, 3 * m))


def average(F_hat: PairBlocks, triplets: np.ndarray, method: str,
            options: AveragingOptions = AveragingOptions(), progress=None, cancel=None) -> AveragingResult:
    """Average the (normalised, unit-Frobenius) blocks F_hat over `triplets` (m, 3)."""
    if method not in SETTINGS:
        raise ValueError(f"unknown averaging method {method!r}")
    proj_name, essential = SETTINGS[method]
    project = PROJECTIONS[proj_name]
    triplets = np.sort(np.asarray(triplets, dtype=int), axis=1)
    m = len(triplets)
    if m == 0:
        raise ValueError("averaging needs at least one triplet")
    tp = F_hat.triplet_pair_index(triplets)
    used = np.unique(tp)
    S = _scatter_matrix(tp, len(F_hat.pairs))
    lam = options.data_weight
    Fh = F_hat.blocks
    Fk = assemble_triplets(Fh, tp)
    fk_norm = np.linalg.norm(Fk, axis=(1, 2))
    Y = Fh.copy()
    G = np.zeros((m, 9, 9))
    w = np.ones(m)
    primal, dual = [], []
    converged = False
    it = 0
    rho = 1.0
    alpha = options.relaxation
    for it in range(1, options.max_iterations + 1):
        Yk = assemble_triplets(Y, tp)
        X = project(Yk - G)
        Xr = alpha * X + (1.0 - alpha) * Yk
        # weighted per-pair mean of (X_k + G_k), with the data term
        Z = triplet_upper_blocks(Xr + G) * w[:, None, None, None]  # (m, 3, 3, 3)
        wsum = S @ np.repeat(w, 3)
        acc = (S @ Z.reshape(3 * m, 9)).reshape(-1, 3, 3)
        Y_new = Y.copy()
        Y_new[used] = (lam * Fh[used] + rho * acc[used] / wsum[used, None, None]) / (rho + lam)
        if essential:
            Y_new[used] = project_essential_blocks(Y_new[used])
        Yk_new = assemble_triplets(Y_new, tp)
        G += Xr - Yk_new
        scale = max(np.linalg.norm(Yk_new), 1e-300)
        r = np.linalg.norm(X - Yk_new) / scale
        s = np.linalg.norm(Yk_new - Yk) / scale
        primal.append(float(r))
        dual.append(float(s))
        Y = Y_new
        if options.adaptive_rho and it % 5 == 0:
            if r > 10 * s:
                rho *= 2.0
                G /= 2.0
            elif s > 10 * r:
                rho /= 2.0
                G *= 2.0
        if options.irls and it % options.irls_every == 0:
            res = np.linalg.norm(Yk_new - Fk, axis=(1, 2)) / np.maximum(fk_norm, 1e-300)
            w = 1.0 / np.maximum(res, options.irls_floor)
            w /= w.mean()
        if progress is not None and it % 10 == 0:
            progress(it / options.max_iterations, f"ADMM iteration {it}, primal {r:.2e}, dual {s:.2e}")
        if cancel is not None and cancel():
            break
        if it >= options.min_iterations and r < options.tolerance and s < options.tolerance:
            converged = True
            break
    Yk = assemble_triplets(Y, tp)
    res = np.linalg.norm(Yk - Fk, axis=(1, 2)) / np.maximum(fk_norm, 1e-300)
    dist = np.linalg.norm(X - Fk, axis=(1, 2)) / np.maximum(fk_norm, 1e-300)
    return AveragingResult(F_hat.copy(Y), it, converged, primal, dual, w, res, dist)
