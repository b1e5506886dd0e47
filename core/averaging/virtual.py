"""Virtual cameras for collinear triplets (paper section 4.2, eq. 6 and 7).

A 3-view match of a collinear triplet (a, b, c) defines a virtual camera
centred at its 3D point X, with the orientation of the triplet's middle
camera b. Its tensors with the real cameras need no X at all:

    F_iX ~ [x_i]x V_i^-T V_b^T      (eq. 6)

where x_i is the match in image i. Calibrated, V_i^-T V_b^T = R_i R_b^T is
the relative rotation of the measured E_ib (its cheirality fixed by the
pair's 2-view inliers). Uncalibrated, it is the left 3x3 block of camera i in
the triplet's canonical frame (P_b = [I | 0], section 4.1.2, with the free a
fixed by 3-view matches). Choosing X away from the epipoles keeps it off the
line of centres, so the triplets (a, b, X), (a, c, X), (b, c, X) are in
general position and rank-6 averaging applies to them.

The chosen match is not used as measured: it is triangulated with the
triplet's own cameras, whose position along the line comes from all its
3-view matches, and projected back. The virtual camera's tensors then agree
with that all-match geometry instead of carrying one match's noise (which
put the uncalibrated focal length further off on 5 of 6 synthetic runs, and
the reprojection before BA higher on 7 of 9; see `linea benchmark ablation`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import skew
from ..poses import relative_poses, triplet_poses
from ..projective import cameras_collinear_canonical, collinear_basis, solve_third_camera, tensor_equations
from ..nview import PairBlocks


@dataclass
class VirtualCameras:
    """Virtual cameras and their tensors. Node v has id n_images + v in the enriched graph."""

    n_images: int
    anchor: np.ndarray  # (V,) index of the collinear triplet in the cover's list
    triplet: np.ndarray  # (V, 3) its sorted images (a, b, c)
    obs: np.ndarray  # (V, 3) observation indices (into the tracks) of the chosen 3-view match
    pairs: np.ndarray  # (3V, 2) (image, node) pairs
    blocks: np.ndarray  # (3V, 3, 3) tensors in normalised image coordinates, unit Frobenius
    prior_R: np.ndarray | None = None  # (3V, 3, 3) calibrated: expected relative rotation
    prior_t: np.ndarray | None = None  # (3V, 3) calibrated: expected translation direction

    @property
    def n(self) -> int:
        return len(self.anchor)

    @property
    def nodes(self) -> np.ndarray:
        return self.n_images + np.arange(self.n)

    def triplets(self) -> np.ndarray:
        """(3V, 3) sorted triplets (a, b, X), (a, c, X), (b, c, X)."""
        a, b, c = self.triplet.T
        x = self.nodes
        return np.concatenate([np.stack([a, b, x], 1), np.stack([a, c, x], 1), np.stack([b, c, x], 1)])


def choose_matches(owner: np.ndarray, xs: np.ndarray, F: np.ndarray, tp: np.ndarray, epipoles: np.ndarray,
                   sizes: np.ndarray, n_triplets: int, far_quantile: float = 0.75) -> np.ndarray:
    """Index (into owner) of the best 3-view match of each triplet, -1 where none.

    xs (k, 3, 2) pixel matches, F pixel blocks, tp (m, 3) pair indices (ab,
    ac, bc), epipoles (m, 3, 2, 3) as from triplet_epipoles, sizes (m, 3, 2).
    "Away from the epipoles" is taken relative to the triplet's own matches:
    a match qualifies when its distance to the nearest epipole (the minimum
    over the three images, in units of the image's long side) is at least the
    `far_quantile` of its triplet. A point near the epipoles is near the line
    of centres, and the depth of the virtual camera, which carries the scale
    between the triplet's baselines, is then ill-conditioned (in forward
    motion the points near the focus of expansion have no parallax at all).
    Among qualifying matches the best has the smallest sum of symmetric
    epipolar distances over the three pairs.
    """
    if len(owner) == 0:
        return -np.ones(n_triplets, int)
    xh = np.concatenate([xs, np.ones(xs.shape[:2] + (1,))], axis=2)
    total = np.zeros(len(owner))
    for (p, q), col in (((0, 1), 0), ((0, 2), 1), ((1, 2), 2)):
        Fk = F[tp[owner, col]]
        li = np.einsum("kij,kj->ki", Fk, xh[:, q])  # line in image p
        lj = np.einsum("kji,kj->ki", Fk, xh[:, p])  # line in image q
        r = np.abs(np.einsum("ki,ki->k", xh[:, p], li))
        total += r / np.maximum(np.linalg.norm(li[:, :2], axis=1), 1e-300) + r / np.maximum(np.linalg.norm(lj[:, :2], axis=1), 1e-300)
    e = epipoles[owner]  # (k, 3, 2, 3)
    w = e[..., 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    ex = e[..., :2] / w
    d = np.linalg.norm(xs[:, :, None, :] - ex, axis=-1).min(axis=2)  # (k, 3)
    d = (d / sizes[owner].max(axis=2)).min(axis=1)
    # per-triplet quantile of d, by ranking within each triplet
    order = np.lexsort((d, owner))
    start = np.searchsorted(owner[order], owner[order], side="left")
    count = np.bincount(owner, minlength=n_triplets)[owner[order]]
    rank = np.empty(len(order))
    rank[order] = (np.arange(len(order)) - start) / np.maximum(count - 1, 1)
    score = np.where(rank >= far_quantile, total, np.inf)
    order = np.lexsort((score, owner))
    first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
    out = -np.ones(n_triplets, int)
    out[owner[first]] = first
    return out


def reprojected_match(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The match x (V, 3, 3) triangulated with its triplet's cameras P (V, 3, 3, 4) and projected back.

    The triplet's cameras come from all its 3-view matches; the reprojected
    match agrees with them exactly, so the virtual camera's tensors carry
    that all-match geometry rather than one match's noise.
    """
    rows = skew(x) @ P  # (V, 3, 3, 4): x_i x (P_i X) = 0
    _, _, vt = np.linalg.svd(rows.reshape(len(P), 9, 4))
    X = vt[:, -1]
    y = np.einsum("vkij,vj->vki", P, X)
    return y / np.where(np.abs(y[..., 2:3]) > 1e-300, y[..., 2:3], 1.0)


def build_virtual_cameras(n_images: int, anchor: np.ndarray, triplets: np.ndarray, chosen_obs: np.ndarray,
                          xs_norm: np.ndarray, blocks: PairBlocks, calibrated: bool,
                          pair_corr: tuple | None = None, tri_corr: tuple | None = None) -> VirtualCameras:
    """Tensors of one virtual camera per collinear triplet.

    triplets (V, 3) sorted; xs_norm (V, 3, 3) the chosen match in each image,
    homogeneous normalised coordinates (K^-1 x calibrated, Hartley
    otherwise); blocks the measured normalised tensors. Calibrated needs
    pair_corr (owner over blocks' pairs, xi, xj) for the cheirality of E_ib;
    tri_corr (owner over triplets, xa, xb, xc) gives the triplet's own
    cameras (uncalibrated: needed, for a), from which the match is reprojected.
    """
    V = len(triplets)
    tp = blocks.triplet_pair_index(triplets)
    nodes = n_images + np.arange(V)
    if calibrated:
        # relative rotations R_ab (of pair ab) and R_bc: R_a R_b^T = R_ab, R_c R_b^T = R_bc^T; where the triplet's
        # own poses exist (its position along the line from all its 3-view matches), its rotations and match
        used = np.unique(tp)
        remap = -np.ones(len(blocks.pairs), int)
        remap[used] = np.arange(len(used))
        owner, xi, xj = pair_corr
        keep = remap[owner] >= 0
        R, t, _ = relative_poses(blocks.blocks[used], remap[owner[keep]], xi[keep], xj[keep])
        A = np.stack([R[remap[tp[:, 0]]], np.repeat(np.eye(3)[None], V, 0), np.swapaxes(R[remap[tp[:, 2]]], 1, 2)], 1)
        if tri_corr is not None:
            Rt, Ct, _ = triplet_poses(R[remap[tp]], t[remap[tp]], np.ones(V, bool), tri_corr)
            P = np.concatenate([Rt, -(Rt @ Ct[..., None])], axis=-1)
            ok = np.all(np.isfinite(P), axis=(1, 2, 3))
            xs_norm = xs_norm.copy()
            xs_norm[ok] = reprojected_match(P[ok], xs_norm[ok])
            A[ok] = Rt[ok] @ np.swapaxes(Rt[ok, 1:2], 2, 3)
    else:
        M = blocks.triplet_matrices(triplets)
        owner, xa, xb, xc = tri_corr
        Pa, Pb, Mc, ec = cameras_collinear_canonical(M, owner, xa, xb)
        tensor = tensor_equations(Pa, Mc, ec, np.swapaxes(M[:, 0:3, 6:9], 1, 2))
        a = solve_third_camera(Pa, Pb, Mc, collinear_basis(ec), owner, xa, xb, xc, V, tensor=tensor)
        Pc = Mc + ec[:, :, None] * a[:, None, :]
        P = np.stack([Pa, Pb, Pc], 1)
        A = P[..., :3]
        xs_norm = reprojected_match(P, xs_norm)
    T = skew(xs_norm) @ A  # (V, 3, 3, 3): F_iX for i = a, b, c
    T = T / np.maximum(np.linalg.norm(T, axis=(2, 3), keepdims=True), 1e-300)
    pairs = np.concatenate([np.stack([triplets[:, k], nodes], 1) for k in range(3)])
    out = VirtualCameras(n_images, np.asarray(anchor), triplets, chosen_obs, pairs,
                         np.concatenate([T[:, k] for k in range(3)]))
    if calibrated:
        out.prior_R = np.concatenate([A[:, k] for k in range(3)])
        out.prior_t = -np.concatenate([xs_norm[:, k] for k in range(3)])
    return out
