"""Projective cameras from consistent triplet matrices.

General position (rank 6): write the triplet matrix as F = X X^T - Y Y^T
from its eigenpairs, then as F = U V^T + V U^T with U = (X + Y')/sqrt2,
V = (X - Y')/sqrt2, where Y' pairs and signs the columns of Y. Each camera is
P_i = V_i^-T [I | -t_i] with [t_i]x the skew part of V_i^-1 U_i. All 6
pairings times 8 sign patterns (which include swapping the roles of U and V)
are tried at once, and the one that best reproduces F is kept: with noise the
choice matters.

Collinear (rank 4, paper section 4.1.2): the middle camera is [I | 0], the
first is [[e_a]x F_ab | e_a], and the third is [[e_c]x F_cb | 0] + e_c a^T,
whose free a in R^4 is fixed by least squares from 3-view correspondences.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

from .batched import split_map
from .geometry import skew, vex

_PERMS = np.array(list(permutations(range(3))))  # (6, 3)
_SIGNS = np.array([[1 - 2 * ((k >> b) & 1) for b in range(3)] for k in range(8)], float)  # (8, 3)


def _reproduce(V: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Upper blocks (ab, ac, bc) of the triplet matrix of cameras (V, t) (..., 3, 3[, 3])."""
    idx = ((0, 1), (0, 2), (1, 2))
    out = []
    for a, b in idx:
        out.append(V[..., a, :, :] @ skew(t[..., a, :] - t[..., b, :]) @ np.swapaxes(V[..., b, :, :], -1, -2))
    return np.stack(out, axis=-3)


def _relative_fit(B: np.ndarray, Bhat: np.ndarray) -> np.ndarray:
    """Residual of each reproduced block against the target after the best scale per block."""
    num = np.sum(B * Bhat, axis=(-2, -1))
    den = np.sum(B * B, axis=(-2, -1))
    s = np.divide(num, den, out=np.zeros_like(num), where=den > 1e-300)
    r = B * s[..., None, None] - Bhat
    return np.sqrt(np.sum(r ** 2, axis=(-3, -2, -1)) / np.maximum(np.sum(Bhat ** 2, axis=(-3, -2, -1)), 1e-300))


def cameras_general(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cameras (m, 3, 3, 4) from consistent rank-6 triplet matrices M (m, 9, 9), and the fit residual."""
    m = len(M)
    M = 0.5 * (M + np.swapaxes(M, 1, 2))
    w, v = np.linalg.eigh(M)
    order = np.argsort(w, axis=1)
    w = np.take_along_axis(w, order, 1)
    v = np.take_along_axis(v, order[:, None, :], 2)
    X = v[:, :, 6:9] * np.sqrt(np.maximum(w[:, None, 6:9], 0))
    Y = v[:, :, 0:3] * np.sqrt(np.maximum(-w[:, None, 0:3], 0))
    # candidates: Y' = Y[:, :, perm] * signs -> (m, 48, 9, 3)
    Yp = Y[:, :, _PERMS]  # (m, 9, 6, 3)
    Yp = np.transpose(Yp, (0, 2, 1, 3))[:, :, None] * _SIGNS[None, None, :, None, :]  # (m, 6, 8, 9, 3)
    Yp = Yp.reshape(m, 48, 9, 3)
    U = (X[:, None] + Yp) / np.sqrt(2.0)
    V = (X[:, None] - Yp) / np.sqrt(2.0)
    U = U.reshape(m, 48, 3, 3, 3)
    V = V.reshape(m, 48, 3, 3, 3)
    det = np.linalg.det(V)
    ok = np.all(np.abs(det) > 1e-12 * np.max(np.abs(V), axis=(-2, -1)) ** 3, axis=-1)
    Vs = np.where(ok[..., None, None, None], V, np.eye(3))
    T = np.linalg.solve(Vs, U)
    t = vex(T)
    upper = np.stack([M[:, 0:3, 3:6], M[:, 0:3, 6:9], M[:, 3:6, 6:9]], axis=1)
    res = _relative_fit(_reproduce(Vs, t), upper[:, None])
    res[~ok] = np.inf
    best = np.argmin(res, axis=1)
    r = np.arange(m)
    Vb, tb = Vs[r, best], t[r, best]
    return vt_to_cameras(Vb, tb), res[r, best]


def vt_to_cameras(V: np.ndarray, t: np.ndarray) -> np.ndarray:
    """P = V^-T [I | -t] for batches of V (..., 3, 3) and t (..., 3)."""
    A = np.swapaxes(np.linalg.inv(V), -1, -2)
    return np.concatenate([A, -(A @ t[..., None])], axis=-1)


def null_left(F: np.ndarray) -> np.ndarray:
    """Unit e with e^T F = 0 for each 3x3 F (..., 3, 3)."""
    u, _, _ = np.linalg.svd(F)
    return u[..., :, 2]


def realising_cameras(Fab: np.ndarray, Fcb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras that realise F_ab and F_cb with P_b = [I | 0] (Hartley and Zisserman, result 9.14).

    Returns P_a = [[e_a]x F_ab | e_a] (m, 3, 4), and M_c (m, 3, 4), e_c (m, 3)
    of P_c = M_c + e_c a^T, which realises F_cb for every a.
    """
    ea = null_left(Fab)
    ec = null_left(Fcb)
    Pa = np.concatenate([skew(ea) @ Fab, ea[..., None]], axis=-1)
    Mc = np.concatenate([skew(ec) @ Fcb, np.zeros((len(Fcb), 3, 1))], axis=-1)
    return Pa, Mc, ec


def cameras_collinear_canonical(M: np.ndarray, owner: np.ndarray, xa: np.ndarray, xb: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The a-independent part of the collinear triplet cameras.

    Returns P_a (m, 3, 4), P_b = [I | 0] (m, 3, 4), the fixed part M_c
    (m, 3, 4) and e_c (m, 3) of the third camera P_c = M_c + e_c a^T, in a
    frame where every camera is finite. `owner` (k,) and the matches xa, xb
    (k, 3) in views a and b (homogeneous, normalised) choose that frame.
    """
    m = len(M)
    Fab = M[:, 0:3, 3:6]
    Pa, Mc, ec = realising_cameras(Fab, np.swapaxes(M[:, 3:6, 6:9], 1, 2))
    Pb = np.concatenate([np.repeat(np.eye(3)[None], m, 0), np.zeros((m, 3, 1))], axis=-1)
    # In this (Hartley-Zisserman) frame the centre (p, 0) of P_a lies on the plane at infinity,
    # p the right null vector of F_ab. Moving that plane to s p^T X + w = 0 makes all three
    # cameras finite, keeps P_b = [I | 0] and P_c of the form M_c + e_c a^T.
    _, _, vt = np.linalg.svd(Fab)
    p = vt[:, 2, :] * _front_side(Pa, Pb, p=vt[:, 2, :], owner=owner, xa=xa, xb=xb)[:, None]
    Hinv = np.repeat(np.eye(4)[None], m, 0)
    Hinv[:, 3, :3] = -p
    return Pa @ Hinv, Pb, Mc @ Hinv, ec


def _front_side(Pa: np.ndarray, Pb: np.ndarray, p: np.ndarray, owner: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """The sign s (m,) of the plane s p^T X + w = 0 that keeps the matches in front of both cameras.

    The two signs give two different frames, and the virtual cameras built
    in them (eq. 6 takes V_i from this frame) are two different cameras.
    With -s the new plane at infinity runs between the centres of a and b,
    through the scene. The sign of p is whatever the SVD returns, and so is
    that of the averaged F_ab: letting them pick the frame made the
    uncalibrated outlier test 1.7 px on one BLAS and 17-21 px on others
    (issue 13). Cheirality picks it instead: in the right frame a match's
    depths in a and b, sign(det A_a) w_a and w_b, have the same sign
    (Hartley and Zisserman, section 21.6). The product does not depend on
    the signs of p, F_ab, e_a, or the triangulated X; the majority of all
    the triplet's matches decides.
    """
    m = len(Pa)
    s = np.ones(m)
    if len(owner) == 0:
        return s
    X = triangulate_two(Pa[owner], Pb[owner], xa, xb)
    wa = np.einsum("kj,kj->k", Pa[owner, 2], X)
    wb = X[:, 2]
    A_plus = Pa[:, :, :3] - Pa[:, :, 3:] * p[:, None, :]  # the left block of P_a in the frame s = +1
    det = np.linalg.det(A_plus)
    vote = np.bincount(owner, weights=np.sign(det[owner] * wa * wb), minlength=m)
    return np.where(vote < 0, -1.0, 1.0)


def triangulate_two(P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear two-view triangulation, batched: unit homogeneous points (k, 4)."""
    A = np.stack([
        x1[:, 0:1] * P1[:, 2] - P1[:, 0], x1[:, 1:2] * P1[:, 2] - P1[:, 1],
        x2[:, 0:1] * P2[:, 2] - P2[:, 0], x2[:, 1:2] * P2[:, 2] - P2[:, 1],
    ], axis=1)
    A /= np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    return split_map(_null_vector, A)


def _null_vector(A: np.ndarray) -> np.ndarray:
    """The right singular vector of each A's smallest singular value."""
    return np.linalg.svd(A)[2][:, -1]


def solve_third_camera(Pa, Pb, Mc, B, owner, xa, xb, xc, n_triplets: int, robust_rounds: int = 3, tensor=None):
    """Least squares for the free parameters theta (m, L) of P_c = M_c + sum_l theta_l B_l.

    Each 3-view correspondence k of triplet owner[k] (normalised homogeneous
    xa, xb, xc) gives x_c x (P_c X) = 0 with X triangulated from views a and
    b: linear in theta (paper sections 4.1.1 and 4.1.2). Projective
    collinear triplets have B_l = e_c e_l^T (L = 4); calibrated ones have a
    single B = [0 | R_c d] for the position along the line. Gauss-Newton
    steps on the original rows keep full accuracy, and Cauchy reweighting
    damps wrong matches. `tensor` = (A, rhs) (m, 10, L), (m, 10) adds the
    averaged F_ca's equations (`tensor_equations`), as much weight in all as
    the triplet's matches.
    """
    X = triangulate_two(Pa[owner], Pb[owner], xa, xb)
    q = np.cross(xc, np.einsum("kij,kj->ki", Mc[owner], X))  # (k, 3)
    J = np.cross(xc[:, None, :], np.einsum("klij,kj->kli", B[owner], X))  # (k, L, 3)
    L = B.shape[1]
    weight = np.ones(len(owner))
    theta = np.zeros((n_triplets, L))
    for round_ in range(robust_rounds + 1):
        r = q + np.einsum("kl,kli->ki", theta[owner], J)
        err = np.linalg.norm(r, axis=1) / np.maximum(np.linalg.norm(xc, axis=1), 1e-300)
        if round_ > 0:
            scale = max(1.4826 * float(np.median(err)) if len(err) else 1.0, 1e-12)
            weight = 1.0 / (1.0 + (err / (3.0 * scale)) ** 2)
        A = np.zeros((n_triplets, L, L))
        g = np.zeros((n_triplets, L))
        np.add.at(A, owner, np.einsum("kli,kni->kln", J, J) * weight[:, None, None])
        np.add.at(g, owner, np.einsum("kli,ki->kl", J, r) * weight[:, None])
        _add_tensor_term(A, g, theta, tensor, np.bincount(owner, minlength=n_triplets))
        tr = np.trace(A, axis1=1, axis2=2)
        A += (1e-14 * np.maximum(tr, 1e-300))[:, None, None] * np.eye(L)
        theta = theta - np.linalg.solve(A, g[..., None])[..., 0]
    return refine_third_camera(Pa, Pb, Mc, B, theta, owner, xa, xb, xc, tensor=tensor)


def _add_tensor_term(A, g, theta, tensor, count):
    """Add the tensor equations to normal equations A (m, L, L), g (m, L) at theta, weighted by count / 10."""
    if tensor is None:
        return
    At, rhs = tensor
    w = (count / At.shape[1])[:, None, None]
    A += w * (np.swapaxes(At, 1, 2) @ At)
    g += w[:, :, 0] * np.einsum("mri,mr->mi", At, np.einsum("mri,mi->mr", At, theta) - rhs)


def _tensor_cost(theta, tensor, count):
    """Per triplet, the tensor equations' squared residual with the same weight, over the match count."""
    if tensor is None:
        return 0.0
    At, rhs = tensor
    r = np.einsum("mri,mi->mr", At, theta) - rhs
    return np.sum(r ** 2, axis=1) / At.shape[1]


def triangulate_views(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear triangulation from v views, batched: P (k, v, 3, 4), x (k, v, 3) -> X (k, 4) with w = 1.

    Solves the DLT rows for (X, Y, Z) with w fixed to 1, through 3x3 normal
    equations inverted in closed form: a batched SVD of the (2v x 4) systems
    costs about 13 us per point here, this a fraction of that. Points at
    infinity are not needed where this is used (cost evaluation in a finite
    frame).
    """
    xd = x[..., :2] / x[..., 2:3]
    A = np.concatenate([xd[..., 0:1] * P[..., 2, :] - P[..., 0, :], xd[..., 1:2] * P[..., 2, :] - P[..., 1, :]], axis=1)
    A /= np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    A3 = A[..., :3]
    M = np.swapaxes(A3, 1, 2) @ A3
    b = -(np.swapaxes(A3, 1, 2) @ A[..., 3:])[..., 0]
    X = _solve3(M, b)
    return np.concatenate([X, np.ones((len(X), 1))], axis=1)


def _solve3(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched 3x3 solve by the adjugate (M symmetric positive semi-definite here)."""
    a, b_, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 1], M[:, 1, 2], M[:, 2, 2]
    A11, A12, A13 = d * f - e * e, c * e - b_ * f, b_ * e - c * d
    A22, A23, A33 = a * f - c * c, b_ * c - a * e, a * d - b_ * b_
    det = a * A11 + b_ * A12 + c * A13
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    x0 = A11 * b[:, 0] + A12 * b[:, 1] + A13 * b[:, 2]
    x1 = A12 * b[:, 0] + A22 * b[:, 1] + A23 * b[:, 2]
    x2 = A13 * b[:, 0] + A23 * b[:, 1] + A33 * b[:, 2]
    return np.stack([x0, x1, x2], axis=1) / det[:, None]


def _three_view_residuals(Pa, Pb, Pc, owner, xs):
    """(k, 6) reprojection residuals (normalised units) of each match, triangulated in all three views."""
    P = np.stack([Pa[owner], Pb[owner], Pc[owner]], axis=1)  # (k, 3, 3, 4)
    X = triangulate_views(P, xs)
    y = (P @ X[:, None, :, None])[..., 0]
    w = np.where(np.abs(y[..., 2:3]) < 1e-12, 1e-12, y[..., 2:3])
    r = y[..., :2] / w - xs[..., :2] / xs[..., 2:3]
    return r.reshape(len(owner), 6)


def refine_third_camera(Pa, Pb, Mc, B, theta, owner, xa, xb, xc, iterations: int = 8, max_matches: int = 64,
                        tensor=None):
    """Polish theta by Levenberg-Marquardt on the geometric 3-view reprojection error.

    The linear estimate minimises an algebraic error with X triangulated
    from views a and b only. Those X are noisy (short baselines, forward
    motion), and noise in the regressor shrinks the estimate: a systematic
    scale loss of a few percent per triplet that compounds along a sequence.
    Triangulating each match in all three views and minimising its
    reprojection error (Cauchy loss) removes that bias. Per triplet: steps
    that do not lower its cost are rejected and damped. At most
    `max_matches` matches per triplet take part: a handful of parameters
    needs no more, and the cost stays linear in the number of triplets.
    `tensor` (see `solve_third_camera`) keeps the averaged F_ca in the cost.
    """
    m, L = theta.shape
    if len(owner) == 0:
        return theta
    first = np.searchsorted(owner, owner, side="left") if np.all(np.diff(owner) >= 0) else None
    if first is not None:
        sel = (np.arange(len(owner)) - first) < max_matches
        owner, xa, xb, xc = owner[sel], xa[sel], xb[sel], xc[sel]
    xs = np.stack([xa, xb, xc], axis=1)

    def residuals(th):
        return _three_view_residuals(Pa, Pb, Mc + np.einsum("ml,mlij->mij", th, B), owner, xs)

    r = residuals(theta)
    e = np.sqrt(np.sum(r ** 2, axis=1))
    scale = np.maximum(1.4826 * np.median(e), 1e-9)
    count = np.maximum(np.bincount(owner, minlength=m), 1)

    def cost(r, th):
        e2 = np.sum(r ** 2, axis=1)
        return (np.bincount(owner, weights=np.log1p(e2 / scale ** 2), minlength=m)
                + _tensor_cost(th, tensor, count) / scale ** 2 * count) / count

    c = cost(r, theta)
    if L == 1:  # a position along the line: a coarse search in log scale first, robust to a bad start
        for factor in np.exp(np.linspace(-3.0, 3.0, 13)):
            cand = theta * factor
            r_new = residuals(cand)
            c_new = cost(r_new, cand)
            better = c_new < c
            theta = np.where(better[:, None], cand, theta)
            r = np.where(better[owner][:, None], r_new, r)
            c = np.where(better, c_new, c)
    mu = np.full(m, 1e-3)
    for _ in range(iterations):
        h = 1e-6 * (1.0 + np.abs(theta))
        J = np.stack([(residuals(theta + h[:, l:l + 1] * np.eye(L)[l]) - r) / h[owner, l:l + 1] for l in range(L)], axis=2)
        wgt = 1.0 / (1.0 + np.sum(r ** 2, axis=1) / scale ** 2)  # IRLS weights of the Cauchy loss
        A = np.zeros((m, L, L))
        g = np.zeros((m, L))
        np.add.at(A, owner, np.einsum("kil,kin->kln", J, J) * wgt[:, None, None])
        np.add.at(g, owner, np.einsum("kil,ki->kl", J, r) * wgt[:, None])
        _add_tensor_term(A, g, theta, tensor, count)
        diag = np.einsum("mll->ml", A)
        A_damped = A + (mu[:, None] * np.maximum(diag, 1e-300))[:, :, None] * np.eye(L)
        step = -np.linalg.solve(A_damped, g[..., None])[..., 0]
        cand = theta + step
        r_new = residuals(cand)
        c_new = cost(r_new, cand)
        better = c_new < c
        gain = np.max(np.where(better, c - c_new, 0.0) / np.maximum(c, 1e-300)) if m else 0.0
        theta = np.where(better[:, None], cand, theta)
        keep = better[owner]
        r = np.where(keep[:, None], r_new, r)
        c = np.where(better, c_new, c)
        mu = np.where(better, mu * 0.3, mu * 10.0)
        if gain < 1e-12:
            break
    return theta


def tensor_equations(Pa: np.ndarray, Mc: np.ndarray, ec: np.ndarray, Fca: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The linear equations A a = rhs (m, 10, 4), (m, 10) that make (P_c, P_a) agree with F_ca.

    A camera pair agrees with F when P_c^T F_ca P_a is skew-symmetric (Hartley
    and Zisserman, result 9.12): its 10 symmetric entries vanish, linear in a
    for P_c = M_c + e_c a^T. (The pair (c, b) agrees for every a by
    construction.) Each triplet's rows are divided by the size of that
    product, so that a residual is relative. For exactly collinear centres A
    is zero: F_ca then says nothing about a, which only 3-view matches fix.
    """
    C, g = fundamental_product(Pa, Mc, ec, Fca)
    A, rhs = skew_equations(C, g)
    size = np.maximum(np.linalg.norm(C, axis=(1, 2)), 1e-300)[:, None]
    return A / size[:, :, None], rhs / size


def fundamental_product(Pa: np.ndarray, Mc: np.ndarray, ec: np.ndarray, Fca: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P_c^T F_ca P_a = C + a g^T for P_c = M_c + e_c a^T: returns C (m, 4, 4) and g (m, 4)."""
    B = Fca @ Pa  # (m, 3, 4)
    return np.swapaxes(Mc, 1, 2) @ B, np.einsum("mri,mr->mi", B, ec)


def skew_equations(C: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 10 equations A a = rhs (m, 10, 4), (m, 10) that make C + a g^T skew-symmetric."""
    iu, ju = np.triu_indices(4)
    E = np.eye(4)
    A = E[None, iu, :] * g[:, ju, None] + E[None, ju, :] * g[:, iu, None]
    return A, -(C[:, iu, ju] + C[:, ju, iu])


def lstsq_batched(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares per batch through the normal equations, rows pre-scaled."""
    s = np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)
    A, b = A / s, b / s[..., 0]
    AtA = np.einsum("mri,mrj->mij", A, A)
    AtA += 1e-14 * np.trace(AtA, axis1=1, axis2=2)[:, None, None] * np.eye(A.shape[2])
    return np.linalg.solve(AtA, np.einsum("mri,mr->mi", A, b)[..., None])[..., 0]


def collinear_basis(ec: np.ndarray) -> np.ndarray:
    """B_l = e_c e_l^T (m, 4, 3, 4): the directions of the free a in P_c = M_c + e_c a^T."""
    return ec[:, None, :, None] * np.eye(4)[None, :, None, :]
