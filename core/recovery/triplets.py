"""Cameras of every triplet of the cover, from the averaged n-view matrix.

Dispatches each triplet to the right recovery: projective or Euclidean,
general position or collinear (the free parameter fixed from 3-view
correspondences). All triplets of a kind are recovered in one batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..nview import PairBlocks
from ..geometry import fundamental_from_cameras, skew
from ..poses import relative_poses, triplet_poses
from ..projective import (cameras_collinear_canonical, cameras_general, collinear_basis, lstsq_batched,
                         refine_third_camera, solve_third_camera, tensor_equations)


@dataclass
class TripletCameras:
    """Per-triplet cameras in each triplet's own frame (normalised image coordinates)."""

    triplets: np.ndarray  # (m, 3) sorted
    quality: np.ndarray  # (m,) relative tensor residual of the recovered cameras; inf = failed
    P: np.ndarray | None = None  # (m, 3, 3, 4) projective
    R: np.ndarray | None = None  # (m, 3, 3, 3) Euclidean, camera from world
    C: np.ndarray | None = None  # (m, 3, 3)


def _fit(blocks_hat: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """Relative residual of reproduced blocks (m, 3, 3, 3) after the best scale per block."""
    num = np.sum(blocks * blocks_hat, axis=(-2, -1))
    den = np.sum(blocks * blocks, axis=(-2, -1))
    s = np.divide(num, den, out=np.zeros_like(num), where=den > 1e-300)
    r = blocks * s[..., None, None] - blocks_hat
    return np.sqrt(np.sum(r ** 2, axis=(1, 2, 3)) / np.maximum(np.sum(blocks_hat ** 2, axis=(1, 2, 3)), 1e-300))


_PAIRS = ((0, 1), (0, 2), (1, 2))
from .stitch import NO_MATCHES_PENALTY  # quality offset of triplets without 3-view matches (virtual cameras)


def _point_quality(P: np.ndarray, tri_corr, fit: np.ndarray) -> np.ndarray:
    """Stitching preference per triplet (lower is better).

    Triplets with 3-view matches: the median reprojection error of those
    matches (normalised units), which also checks the scale along a line.
    Others: 1 + their tensor fit, so that a triplet whose scale rests on
    matches is preferred wherever one is available.
    """
    from ..projective import _three_view_residuals

    m = len(P)
    q = NO_MATCHES_PENALTY + fit
    if tri_corr is None or len(tri_corr[0]) == 0:
        return q
    owner, xa, xb, xc = tri_corr
    ok = np.all(np.isfinite(P[owner]), axis=(1, 2, 3))
    owner = owner[ok]
    if len(owner) == 0:
        return q
    r = _three_view_residuals(P[:, 0], P[:, 1], P[:, 2], owner, np.stack([xa[ok], xb[ok], xc[ok]], axis=1))
    e = np.sqrt(np.sum(r.reshape(-1, 3, 2) ** 2, axis=2)).mean(axis=1)
    order = np.lexsort((e, owner))
    o, es = owner[order], e[order]
    start = np.searchsorted(o, np.arange(m), side="left")
    count = np.bincount(o, minlength=m)
    has = count >= 3
    med = es[np.minimum(start + count // 2, len(es) - 1)]
    q[has] = med[has]
    q[~np.isfinite(fit)] = np.inf
    return q


def _upper(M: np.ndarray) -> np.ndarray:
    return np.stack([M[:, 0:3, 3:6], M[:, 0:3, 6:9], M[:, 3:6, 6:9]], axis=1)


def recover_projective(Y: PairBlocks, triplets: np.ndarray, collinear: np.ndarray,
                       tri_corr: tuple | None, min_matches: int = 6) -> TripletCameras:
    """Projective cameras per triplet. tri_corr = (owner, xa, xb, xc) homogeneous normalised points.

    Triplets with 3-view matches use the canonical frame of their first
    pair (P_b = [I | 0], P_a from F_ab) and P_c = M_c + e_c a^T, with a from
    F_ac in general position or from the matches when collinear, then
    polished on the matches' reprojection error. Recovering a thin triangle
    from its three tensors alone is ill-conditioned (on House, tens of
    pixels of triplet reprojection error), and the matches pin it down.
    Triplets without matches (those of virtual cameras) use the eigenvector
    factorisation of the rank-6 matrix.
    """
    t = np.sort(triplets, axis=1)
    m = len(t)
    M = Y.triplet_matrices(t)
    P = np.full((m, 3, 3, 4), np.nan)
    col = np.asarray(collinear, bool)
    owner, xa, xb, xc = tri_corr if tri_corr is not None else (np.zeros(0, int),) + (np.zeros((0, 3)),) * 3
    enough = np.bincount(owner, minlength=m) >= min_matches
    gen = np.flatnonzero(~col & ~enough)
    if len(gen):
        P[gen], _ = cameras_general(M[gen])
    idx = np.flatnonzero(enough)
    if len(idx):
        remap = -np.ones(m, int)
        remap[idx] = np.arange(len(idx))
        keep = remap[owner] >= 0
        o = remap[owner[keep]]
        Pa, Pb, Mc, ec = cameras_collinear_canonical(M[idx], o, xa[keep], xb[keep])
        B = collinear_basis(ec)
        At, rhs = tensor_equations(Pa, Mc, ec, np.swapaxes(M[idx, 0:3, 6:9], 1, 2))
        a = np.zeros((len(idx), 4))
        c = col[idx]
        if np.any(c):
            ci = np.flatnonzero(c)
            r2 = -np.ones(len(idx), int)
            r2[ci] = np.arange(len(ci))
            k2 = r2[o] >= 0
            a[ci] = solve_third_camera(Pa[ci], Pb[ci], Mc[ci], B[ci], r2[o[k2]], xa[keep][k2], xb[keep][k2], xc[keep][k2],
                                       len(ci), tensor=(At[ci], rhs[ci]))
        if np.any(~c):
            gi = np.flatnonzero(~c)
            a[gi] = lstsq_batched(At[gi], rhs[gi])
            r2 = -np.ones(len(idx), int)
            r2[gi] = np.arange(len(gi))
            k2 = r2[o] >= 0
            a[gi] = refine_third_camera(Pa[gi], Pb[gi], Mc[gi], B[gi], a[gi], r2[o[k2]], xa[keep][k2], xb[keep][k2], xc[keep][k2],
                                        tensor=(At[gi], rhs[gi]))
        Pc = Mc + ec[:, :, None] * a[:, None, :]
        P[idx] = np.stack([Pa, Pb, Pc], axis=1)
    ok = np.all(np.isfinite(P), axis=(1, 2, 3))
    fit = np.full(m, np.inf)
    if np.any(ok):
        rep = np.stack([fundamental_from_cameras(P[ok, a], P[ok, b]) for a, b in _PAIRS], axis=1)
        fit[ok] = _fit(_upper(M[ok]), rep)
    return TripletCameras(t, _point_quality(P, tri_corr, fit), P=P)


def _known(pair_rotations: np.ndarray | None, used: np.ndarray) -> np.ndarray | None:
    """pair_rotations (given for the first pairs of Y) at the pairs `used`, NaN beyond them."""
    if pair_rotations is None:
        return None
    out = np.full((len(used), 3, 3), np.nan)
    real = used < len(pair_rotations)
    out[real] = pair_rotations[used[real]]
    return out


def recover_euclidean(Y: PairBlocks, triplets: np.ndarray, collinear: np.ndarray,
                      pair_corr: tuple, tri_corr: tuple | None, priors: tuple | None = None,
                      pair_rotations: np.ndarray | None = None) -> TripletCameras:
    """Rotations and centres per triplet from averaged essential blocks.

    pair_corr = (owner, xi, xj): 2-view correspondences (homogeneous
    normalised) owned by pair indices of Y, for cheirality. priors =
    (has_prior, R, t) per pair of Y, for pairs without images (virtual cameras).
    pair_rotations (k, 3, 3), for the first k pairs of Y (NaN: none), replace
    the rotations of the averaged blocks, whose translation directions stay:
    a collinear triplet's baseline ratio comes from its 3-view matches, and a
    rotation error biases it. On a 500-camera KITTI trajectory whose start is
    a curve, the averaged blocks' rotations were off by 0.17 degrees there
    (the measured pairs' by 0.04), which biased each triplet's log baseline
    ratio by +0.01 to +0.03; over fifty triplets that made the stitched steps
    three times too long.
    """
    t = np.sort(triplets, axis=1)
    tp = Y.triplet_pair_index(t)
    used = np.unique(tp)
    remap = -np.ones(len(Y.pairs), int)
    remap[used] = np.arange(len(used))
    owner, xi, xj = pair_corr
    keep = remap[owner] >= 0
    hp, pR, pt = priors if priors is not None else (None, None, None)
    R, tt, _ = relative_poses(Y.blocks[used], remap[owner[keep]], xi[keep], xj[keep],
                              None if pR is None else pR[used], None if pt is None else pt[used],
                              None if hp is None else hp[used], _known(pair_rotations, used))
    Rt, Ct, closure = triplet_poses(R[remap[tp]], tt[remap[tp]], collinear, tri_corr)
    rep = np.stack([Rt[:, a] @ skew(Ct[:, a] - Ct[:, b]) @ np.swapaxes(Rt[:, b], 1, 2) for a, b in _PAIRS], axis=1)
    fit = _fit(Y.blocks[tp], rep)
    fit[~np.isfinite(closure)] = np.inf
    fit[~np.all(np.isfinite(Ct), axis=(1, 2))] = np.inf
    P = np.concatenate([Rt, -(Rt @ Ct[..., None])], axis=-1)
    return TripletCameras(t, _point_quality(P, tri_corr, fit), R=Rt, C=Ct)
