"""Averaging of pairwise bifocal tensors over a triplet cover by ADMM (triplet splitting).

The unknown is the n-view matrix Y (pair blocks, zero diagonal). Each triplet
k holds a 9x9 copy X_k that is projected onto the constraint set, and a scaled
dual G_k. One iteration is one batched eigendecomposition over all triplets:

    X_k = proj(Y_k - G_k)
    Y   = (lam * F_hat + weighted mean_k (X_k + G_k)) / (1 + lam)   per pair block
    G_k = G_k + X_k - Y_k

Settings: GPSFM (F, rank 6), GESFM (E, paper eq. 8), R4-F (rank 4, paper
eq. 5) and R4-E (paper eq. 4). A triplet's rank and signature do not change
when its pair blocks are rescaled independently, so the spectral sets need no
scale variables: triplets agree through the blocks they share. Eq. 8's last
condition (X + Y a block rotation) makes a triplet's block norms follow its
baselines; there the data term pulls each block towards its measured block
times one scale per pair, synchronised once over all triplets' baseline
ratios. GESFM's spectral set alone (paired spectrum and essential blocks) is
the default, `essential_constraints="spectral"`: see `AveragingOptions`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csr_matrix
from scipy.sparse.linalg import lsqr

from ..batched import split_map
from ..nview import PairBlocks, assemble_triplets, triplet_upper_blocks
from .projections import (PROJECTIONS, project_consistent_essential, project_essential_blocks, triangle_norms,
                          triplet_rotations)

ESSENTIAL_CONSTRAINTS = ("spectral", "eq8")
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
    Checked again on data that chose nothing here (`linea benchmark defaults`: synthetic KITTI 00 and 07
    windows, Herz-Jesu, six track files, three seeds): a factor of three either way moved no error of the
    default pipeline after BA by more than 0.4 %; on the paper's chain alone lambda 0.03 was lower on 14 of
    21 runs (median 6 %), but it raised the uncalibrated error after BA on 5 of 18 (Corridor 65 %).
    """

    data_weight: float = 0.01
    max_iterations: int = 500  # 0: no averaging, the measured blocks as they are (the ablation's baseline)
    min_iterations: int = 5
    tolerance: float = 1e-5  # relative primal and dual residuals
    irls: bool = False  # reweight triplets by 1 / ||X_k - F_hat_k|| against outlier tensors
    irls_every: int = 10
    irls_floor: float = 1e-3
    relaxation: float = 1.0  # over-relaxation alpha in [1, 1.8]
    adaptive_rho: bool = True  # residual balancing of the penalty
    # GESFM's set: "spectral" (paired spectrum and essential blocks) or "eq8" (X + Y a block rotation too).
    # Eq. 8 is not the default: on the synthetic scenes it helped only VC on kitti, and there its end
    # point moved by up to 4 % with the BLAS kernels (README, "Ablation")
    essential_constraints: str = "spectral"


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
    essential_constraints: str | None = None  # GESFM's set as used: eq8 or spectral (None for the other settings)


def _distance(M: np.ndarray, Fk: np.ndarray, fk_norm: np.ndarray, scaled: bool) -> np.ndarray:
    """||M_k - F_k|| / ||F_k|| per triplet; with scale variables, after the best scale of each of M_k's blocks."""
    if scaled:
        B, Bh = triplet_upper_blocks(M), triplet_upper_blocks(Fk)
        num, den = np.einsum("mbij,mbij->mb", B, Bh), np.einsum("mbij,mbij->mb", B, B)
        s = np.divide(num, den, out=np.zeros_like(num), where=den > 1e-300)
        d = np.sqrt(2.0 * np.sum((B * s[..., None, None] - Bh) ** 2, axis=(1, 2, 3)))
        return d / np.maximum(fk_norm, 1e-300)
    return np.linalg.norm(M - Fk, axis=(1, 2)) / np.maximum(fk_norm, 1e-300)


def _scatter_matrix(tp: np.ndarray, n_pairs: int) -> csr_matrix:
    """Sparse (P, 3m) matrix summing the 3 pair blocks of each triplet into their pairs."""
    m = len(tp)
    return csr_matrix((np.ones(3 * m), (tp.ravel(), np.arange(3 * m))), shape=(n_pairs, 3 * m))


def _projection(method: str, eq8: bool, Fk: np.ndarray, collinear: np.ndarray | None, block_weights: np.ndarray):
    """The triplet projection of `method`.

    GESFM with eq. 8 projects general-position triplets onto the consistent
    set and the collinear ones onto its paired spectrum only: a collinear
    triplet's pair rotations are ambiguous up to a half turn about the line,
    so its nearest consistent matrix jumps between two branches. The others
    keep the rotation branches that their measured blocks Fk pick: choosing
    again at each iteration, where two branches are close, took VC on the
    synthetic kitti scene (seed 0, the paper's chain) from 0.036 to 0.076 m.
    `block_weights` (m, 3) weigh the blocks in the consistent fit.
    """
    one_by_one = PROJECTIONS[SETTINGS[method][0]]
    spectral = lambda Z: split_map(one_by_one, Z)  # noqa: E731 - each triplet on its own: over threads
    if not eq8:
        return spectral
    col = np.zeros(len(Fk), bool) if collinear is None else np.asarray(collinear, bool)
    if col.all():
        return spectral
    reference = triplet_rotations(triplet_upper_blocks(Fk[~col]))

    def project(Z):
        X = np.empty_like(Z)
        X[col] = spectral(Z[col])
        X[~col] = project_consistent_essential(Z[~col], block_weights[~col], reference)
        return X
    return project


def synchronised_scales(Fk: np.ndarray, tp: np.ndarray, n_pairs: int, general: np.ndarray) -> np.ndarray:
    """Per-pair scales (n_pairs,) that agree best with the baseline ratios of the triplets Fk (m, 9, 9).

    Each general-position triplet fixes the ratios of its three baselines
    (`triangle_norms`); one log-linear least squares over all of them, with a
    free offset each, gives every pair one norm. Pairs in no such triplet
    keep 1. The scaled blocks are eq. 8's data targets and its starting
    point: consistent for exact data, so the truth is a fixed point. A data
    term that left each scale free made the ADMM drift, and its end point
    follow the rounding (1e-5 against 1e-8 under other BLAS kernels).
    """
    k = np.flatnonzero(general)
    scales = np.ones(n_pairs)
    if len(k) == 0:
        return scales
    norms = triangle_norms(Fk[k])  # (k, 3)
    ok = np.all(norms > 1e-12 * max(norms.max(), 1e-300), axis=1)
    k, norms = k[ok], norms[ok]
    pairs, col = np.unique(tp[k].ravel(), return_inverse=True)
    rows = np.arange(3 * len(k))
    A = sp.hstack([sp.csr_matrix((np.ones(len(rows)), (rows, col)), shape=(len(rows), len(pairs))),
                   -sp.csr_matrix((np.ones(len(rows)), (rows, np.repeat(np.arange(len(k)), 3))), shape=(len(rows), len(k)))])
    x = lsqr(A, np.log(norms.ravel()), atol=1e-15, btol=1e-15, iter_lim=10 * A.shape[1])[0]  # minimum norm: fixes each part's offset
    log_s = x[:len(pairs)]
    scales[pairs] = np.exp(log_s - log_s.mean())
    return scales


def average(F_hat: PairBlocks, triplets: np.ndarray, method: str,
            options: AveragingOptions = AveragingOptions(), progress=None, cancel=None,
            collinear: np.ndarray | None = None) -> AveragingResult:
    """Average the (normalised, unit-Frobenius) blocks F_hat over `triplets` (m, 3).

    `collinear` (m,) flags triplets whose cameras are (nearly) on a line;
    eq. 8 projects only the others onto its full set (see `_projection`).
    """
    if method not in SETTINGS:
        raise ValueError(f"unknown averaging method {method!r}")
    if options.essential_constraints not in ESSENTIAL_CONSTRAINTS:
        raise ValueError(f"unknown essential constraints {options.essential_constraints!r}")
    essential = SETTINGS[method][1]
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
    target = Fh  # the data term lam |Y_ij - target_ij|^2
    scaled = method == "gesfm" and options.essential_constraints == "eq8"
    block_weights = np.ones((m, 3))
    if scaled:
        general = np.ones(m, bool) if collinear is None else ~np.asarray(collinear, bool)
        scales = synchronised_scales(Fk, tp, len(Fh), general)
        target = Fh * scales[:, None, None]
        # one fixed metric, relative to each block's starting norm: a short baseline's small block
        # would otherwise yield its direction to the others'
        block_weights = 1.0 / scales[tp] ** 2
    used_set = ("eq8" if scaled else "spectral") if method == "gesfm" else None
    if options.max_iterations == 0:
        zero = np.zeros(m)
        return AveragingResult(F_hat.copy(target.copy()), 0, True, weights=np.ones(m), triplet_residual=zero,
                               triplet_distance=zero, essential_constraints=used_set)
    project = _projection(method, scaled, Fk, collinear, block_weights)
    Y = target.copy()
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
        mean = acc[used] / wsum[used, None, None]
        Y_new[used] = (lam * target[used] + rho * mean) / (rho + lam)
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
            res = _distance(Yk_new, Fk, fk_norm, scaled)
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
    res = _distance(Yk, Fk, fk_norm, scaled)
    dist = _distance(X, Fk, fk_norm, scaled)
    return AveragingResult(F_hat.copy(Y), it, converged, primal, dual, w, res, dist, used_set)
