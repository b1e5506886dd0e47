"""Small batched geometry helpers shared by every stage.

All functions accept a leading batch shape, so callers never loop over
cameras, pairs or triplets in Python.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for v of shape (..., 3): the matrix with [v]x w = v x w."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def vex(m: np.ndarray) -> np.ndarray:
    """The vector of the skew part of m (..., 3, 3), the inverse of `skew`."""
    a = 0.5 * (m - np.swapaxes(m, -1, -2))
    return np.stack([a[..., 2, 1], a[..., 0, 2], a[..., 1, 0]], axis=-1)


def project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each 3x3 matrix in m (..., 3, 3)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


_W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def essential_rotations(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two rotations R (..., 2, 3, 3) with E ~ [t]x R, and the unit t (..., 3) up to sign, of each E (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))[..., None, None]
    Vt = Vt * np.sign(np.linalg.det(Vt))[..., None, None]
    return np.stack([U @ _W @ Vt, U @ _W.T @ Vt], axis=-3), U[..., :, 2]


def rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    """Rotation angle of each rotation matrix r (..., 3, 3), in degrees.

    From ||R - I||_F = 2 sqrt(2) sin(angle / 2), which stays exact near 0
    where arccos of the trace loses half the digits.
    """
    d = np.linalg.norm(r - np.eye(3), axis=(-2, -1)) / (2.0 * np.sqrt(2.0))
    return np.degrees(2.0 * np.arcsin(np.clip(d, 0.0, 1.0)))


def rotation_about(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rodrigues: rotations by `angle` (radians) about unit `axis` (..., 3)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.asarray(angle, dtype=float)[..., None, None]
    k = skew(axis)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def homogeneous(x: np.ndarray) -> np.ndarray:
    """Append a 1 to the last axis."""
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def normalised_points(N: np.ndarray, image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels xy (k, 2) of images `image` (k,) as homogeneous points N[image] x, scaled to a last coordinate of 1."""
    x = np.einsum("kij,kj->ki", N[image], np.c_[xy, np.ones(len(xy))])
    return x / x[:, 2:3]


def unit_frobenius(m: np.ndarray) -> np.ndarray:
    """Scale each 3x3 block (..., 3, 3) to unit Frobenius norm (zero blocks stay zero)."""
    n = np.linalg.norm(m, axis=(-2, -1), keepdims=True)
    return np.divide(m, n, out=np.zeros_like(m), where=n > 0)


def projection_from_pose(K: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """P = K R [I | -C] for camera-from-world rotation R and centre C (batched)."""
    Rt = np.concatenate([R, -(R @ C[..., None])], axis=-1)
    return K @ Rt


def fundamental_from_cameras(Pi: np.ndarray, Pj: np.ndarray) -> np.ndarray:
    """F with x_i^T F x_j = 0 for two finite cameras (batched, 3x4 each).

    F = [e_i]x P_i P_j^+ where e_i = P_i C_j is the epipole of camera j in image i.
    """
    Cj = camera_centre(Pj)
    ei = np.einsum("...ab,...b->...a", Pi, Cj)
    Pj_pinv = np.linalg.pinv(Pj)
    return skew(ei) @ Pi @ Pj_pinv


def camera_centre(P: np.ndarray) -> np.ndarray:
    """Homogeneous centre (null vector) of each camera P (..., 3, 4)."""
    _, _, vt = np.linalg.svd(P)
    return vt[..., -1, :]


def radial_distort(x: np.ndarray, k: np.ndarray | float) -> np.ndarray:
    """COLMAP's SIMPLE_RADIAL lens: normalised points x (..., 2) to x (1 + k |x|^2)."""
    k = np.asarray(k, float)[..., None]
    return x * (1.0 + k * np.sum(x * x, axis=-1, keepdims=True))


def radial_undistort(x: np.ndarray, k: np.ndarray | float, iterations: int = 20) -> np.ndarray:
    """The inverse of `radial_distort`: solve r (1 + k r^2) = |x| for r by Newton's method, from r = |x|.

    Where no r exists (k < 0 and |x| beyond the lens model's fold, r = 1 / sqrt(-3k)) the point is NaN.
    """
    k = np.asarray(k, float)
    rd = np.linalg.norm(x, axis=-1)
    r = rd.copy()
    for _ in range(iterations):
        r = r - (r + k * r ** 3 - rd) / (1.0 + 3.0 * k * r ** 2)
    fold = (k < 0) & (r > 1.0 / np.sqrt(np.maximum(-3.0 * k, 1e-300)))
    ok = np.isfinite(r) & (r >= 0) & ~fold & (np.abs(r + k * r ** 3 - rd) <= 1e-9 * np.maximum(rd, 1.0))
    scale = np.divide(r, rd, out=np.ones_like(rd), where=rd > 0)
    return np.where(ok[..., None], x * scale[..., None], np.nan)


def through_lens(xy: np.ndarray, K: np.ndarray, k: float, distort: bool) -> np.ndarray:
    """Pixels (m, 2) through the radial term k of camera K (square pixels): distorted, or undistorted."""
    f, c = 0.5 * (K[0, 0] + K[1, 1]), K[:2, 2]
    x = (xy - c) / f
    return (radial_distort(x, k) if distort else radial_undistort(x, k)) * f + c


def sampson(T: np.ndarray, xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """Sampson distances of correspondences (k, 2) under x_i^T T x_j = 0."""
    hi = np.c_[xi, np.ones(len(xi))]
    hj = np.c_[xj, np.ones(len(xj))]
    Tx = hj @ T.T
    Ttx = hi @ T
    num = np.einsum("ki,ki->k", hi, Tx)
    den = np.sqrt(Tx[:, 0] ** 2 + Tx[:, 1] ** 2 + Ttx[:, 0] ** 2 + Ttx[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)
