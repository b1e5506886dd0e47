"""Calibrated cameras (rotations and centres) from consistent essential triplets.

Each pair block E_pq = [t]x R is split into its four (R, t) candidates, and
the one that puts the pair's 2-view inliers in front of both cameras wins
(cheirality). Pairs with a virtual camera have no image, so they carry a
prior (the expected rotation and translation direction) instead.

A triplet (a, b, c) is then placed in a local frame: R_a = I, C_a = 0,
|C_b - C_a| = 1. In general position the third centre follows from the three
translation directions (they close a triangle). When the centres are
collinear the directions are parallel and leave the position along the line
free (paper section 4.1.1): it is fixed by least squares from 3-view
correspondences.
"""

from __future__ import annotations

import numpy as np

from .geometry import essential_rotations, project_to_so3, rotation_angle_deg
from .projective import solve_third_camera


def essential_candidates(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four (R, t) with E ~ [t]x R, |t| = 1, for each E (P, 3, 3): shapes (P, 4, 3, 3), (P, 4, 3)."""
    R, t = essential_rotations(E)
    return np.repeat(R, 2, axis=1), np.stack([t, -t, t, -t], axis=1)


def two_view_depths(R: np.ndarray, t: np.ndarray, xi: np.ndarray, xj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (d_i, d_j) of correspondences for camera j = [I | 0], camera i = [R | -t].

    With E_ij = [t]x R, a point X in camera j's frame satisfies
    d_i x_i = R X - t and d_j x_j = X (x homogeneous normalised coordinates).
    """
    Rx = np.einsum("kab,kb->ka", R, xj)
    A = np.stack([xi, -Rx], axis=2)  # (k, 3, 2)
    AtA = np.einsum("kai,kaj->kij", A, A)
    Atb = np.einsum("kai,ka->ki", A, -t)
    det = AtA[:, 0, 0] * AtA[:, 1, 1] - AtA[:, 0, 1] ** 2
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    di = (AtA[:, 1, 1] * Atb[:, 0] - AtA[:, 0, 1] * Atb[:, 1]) / det
    dj = (AtA[:, 0, 0] * Atb[:, 1] - AtA[:, 0, 1] * Atb[:, 0]) / det
    return di, dj


def relative_poses(E: np.ndarray, owner: np.ndarray, xi: np.ndarray, xj: np.ndarray,
                   prior_R: np.ndarray | None = None, prior_t: np.ndarray | None = None,
                   has_prior: np.ndarray | None = None, known_R: np.ndarray | None = None):
    """The (R_ij, t_ij) of each pair block E (P, 3, 3), chosen by cheirality.

    owner (k,) assigns correspondences (xi, xj: homogeneous normalised
    coordinates in images i and j) to pairs. Pairs flagged in has_prior
    choose the candidate closest to (prior_R, prior_t) instead. Pairs with a
    finite known_R (P, 3, 3) keep that rotation, and cheirality under it
    decides the sign of t (with a rotation 2 degrees off, forward motion
    put half the points behind either way). Returns R (P, 3, 3),
    t (P, 3) with E ~ [t]x R, and the fraction of the pair's correspondences
    in front of both cameras.
    """
    Rc, tc = essential_candidates(E)
    if known_R is not None:  # with the rotation known, the candidates differ in the sign of t only
        known = np.all(np.isfinite(known_R), axis=(1, 2))
        Rc[known] = known_R[known][:, None]
    n_pairs = len(E)
    score = np.zeros((n_pairs, 4))
    if len(owner):
        for c in range(4):
            di, dj = two_view_depths(Rc[owner, c], tc[owner, c], xi, xj)
            score[:, c] = np.bincount(owner, weights=((di > 0) & (dj > 0)).astype(float), minlength=n_pairs)
    counts = np.maximum(np.bincount(owner, minlength=n_pairs), 1) if len(owner) else np.ones(n_pairs)
    front = score / counts[:, None]
    if has_prior is not None and np.any(has_prior):
        hp = np.flatnonzero(has_prior)
        ang = rotation_angle_deg(np.swapaxes(Rc[hp], -1, -2) @ prior_R[hp][:, None])
        agree = np.einsum("pcj,pj->pc", tc[hp], prior_t[hp]) > 0
        front[hp] = agree * 1.0 - ang / 360.0
    best = np.argmax(front, axis=1)
    r = np.arange(n_pairs)
    return Rc[r, best], tc[r, best], front[r, best]


def triplet_poses(Rp: np.ndarray, tp: np.ndarray, collinear: np.ndarray,
                  points=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local poses of sorted triplets (a, b, c) from the relative poses of (ab, ac, bc).

    Rp (m, 3, 3, 3) and tp (m, 3, 3) hold R_pq, t_pq for the pairs in that
    order, with E_pq ~ [t_pq]x R_pq, R_pq = R_p R_q^T, t_pq ~ R_p (C_p - C_q).
    `points` = (owner, xa, xb, xc) holds 3-view correspondences, needed for
    collinear triplets. Returns R (m, 3, 3, 3) camera-from-world, C (m, 3, 3)
    and a closure residual per triplet (0 for a consistent triplet).
    """
    m = len(Rp)
    Rab, Rac, Rbc = Rp[:, 0], Rp[:, 1], Rp[:, 2]
    Ra = np.repeat(np.eye(3)[None], m, 0)
    Rb = np.swapaxes(Rab, 1, 2)
    Rc = project_to_so3(np.swapaxes(Rac, 1, 2) + np.swapaxes(Rbc, 1, 2) @ Rb)
    u = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
    d_ab = u(tp[:, 0])  # C_a - C_b in the a frame (R_a = I)
    d_ac = u(tp[:, 1])
    d_bc = u(np.einsum("kji,kj->ki", Rb, tp[:, 2]))  # R_b^T t_bc
    # general position: s_ab d_ab + s_bc d_bc - s_ac d_ac = 0
    D = np.stack([d_ab, d_bc, -d_ac], axis=2)
    _, sv, vt = np.linalg.svd(D)
    s = vt[:, -1]
    s = s * np.where(s.sum(axis=1, keepdims=True) < 0, -1.0, 1.0)
    s = s / np.where(np.abs(s[:, :1]) > 1e-300, s[:, :1], 1.0)
    closure = sv[:, 2] / np.maximum(sv[:, 0], 1e-300)
    Cb = -d_ab
    Cc = -s[:, 2:3] * d_ac
    col = np.asarray(collinear, bool)
    if np.any(col):
        if points is None:
            raise ValueError("collinear triplets need 3-view correspondences")
        owner, xa, xb, xc = points
        idx = np.flatnonzero(col)
        remap = -np.ones(m, dtype=int)
        remap[idx] = np.arange(len(idx))
        keep = remap[owner] >= 0
        k = len(idx)
        Pa = np.concatenate([np.repeat(np.eye(3)[None], k, 0), np.zeros((k, 3, 1))], axis=2)
        Pb = np.concatenate([Rb[idx], -(Rb[idx] @ Cb[idx][..., None])], axis=2)
        # P_c = R_c [I | -C_c] with C_c = -beta d_ac:  M_c = [R_c | 0], B = [0 | R_c d_ac]
        Mc = np.concatenate([Rc[idx], np.zeros((k, 3, 1))], axis=2)
        B = np.zeros((k, 1, 3, 4))
        B[:, 0, :, 3] = np.einsum("kij,kj->ki", Rc[idx], d_ac[idx])
        beta = solve_third_camera(Pa, Pb, Mc, B, remap[owner[keep]], xa[keep], xb[keep], xc[keep], k)[:, 0]
        Cc[idx] = -beta[:, None] * d_ac[idx]
        closure[idx] = 0.0
        s[idx, 1] = beta
    R = np.stack([Ra, Rb, Rc], axis=1)
    C = np.stack([np.zeros((m, 3)), Cb, Cc], axis=1)
    bad_sign = np.any(s < 0, axis=1) & ~col
    closure[bad_sign] = np.inf
    return R, C, closure
