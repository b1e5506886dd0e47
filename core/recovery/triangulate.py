"""Linear multi-view triangulation of all tracks at once.

Each observation of a track adds two DLT rows (x p3 - p1, y p3 - p2, rows
normalised) to its track's 4x4 normal matrix. One batched eigendecomposition
then gives every point: no loop over tracks.
"""

from __future__ import annotations

import numpy as np

from ..tracks import Tracks


def triangulate(P: np.ndarray, tracks: Tracks, registered: np.ndarray | None = None,
                N: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous points (n_tracks, 4) and how many registered views each used.

    N (n, 3, 3), if given, maps pixels to a normalised frame per image for
    conditioning; P is in pixels either way.
    """
    if registered is None:
        registered = np.all(np.isfinite(P), axis=(1, 2))
    m = registered[tracks.image]
    img, trk, xy = tracks.image[m], tracks.track[m], tracks.xy[m]
    Pn = P if N is None else N @ P
    Pn = Pn / np.maximum(np.linalg.norm(Pn, axis=(1, 2), keepdims=True), 1e-300)
    x = xy if N is None else (np.einsum("kij,kj->ki", N[img], np.c_[xy, np.ones(len(xy))]))[:, :2]
    Po = Pn[img]
    r1 = x[:, 0:1] * Po[:, 2] - Po[:, 0]
    r2 = x[:, 1:2] * Po[:, 2] - Po[:, 1]
    r1 /= np.maximum(np.linalg.norm(r1, axis=1, keepdims=True), 1e-300)
    r2 /= np.maximum(np.linalg.norm(r2, axis=1, keepdims=True), 1e-300)
    outer = (r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :]).reshape(-1, 16)
    A = np.zeros((tracks.n_tracks, 16))
    for k in range(16):  # 16 bincounts: vectorised over observations
        A[:, k] = np.bincount(trk, weights=outer[:, k], minlength=tracks.n_tracks)
    _, v = np.linalg.eigh(A.reshape(-1, 4, 4))
    X = v[:, :, 0]
    views = np.bincount(trk, minlength=tracks.n_tracks)
    return X, views


def to_euclidean(Xh: np.ndarray) -> np.ndarray:
    """Inhomogeneous points; points at infinity become NaN."""
    w = Xh[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / w
    X[np.abs(w[:, 0]) < 1e-12 * np.linalg.norm(Xh[:, :3], axis=1)] = np.nan
    return X


def depths(P: np.ndarray, Xh: np.ndarray, image: np.ndarray, track: np.ndarray) -> np.ndarray:
    """Signed depth of each observation: positive in front of a metric camera P = K R [I | -C]."""
    A = P[image, :, :3]
    w = np.einsum("kj,kj->k", P[image, 2], Xh[track])
    s = np.sign(np.linalg.det(A)) * np.sign(Xh[track, 3])
    return s * w / np.maximum(np.linalg.norm(A[:, 2], axis=1), 1e-300)
