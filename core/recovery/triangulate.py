"""Linear multi-view triangulation of all tracks at once.

Each observation of a track adds two DLT rows (x p3 - p1, y p3 - p2, rows
normalised) to its track's 4x4 normal matrix. One batched eigendecomposition
then gives every point: no loop over tracks.
"""

from __future__ import annotations

import numpy as np

from ..batched import split_map
from ..tracks import Tracks


# Observations per pass: each holds about 400 bytes of temporaries (its camera, two DLT rows and their
# outer products), so 2^18 of them take about 100 MiB, where 10 million at once took 7 GiB.
CHUNK = 2 ** 18


def triangulate(P: np.ndarray, tracks: Tracks, registered: np.ndarray | None = None,
                N: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous points (n_tracks, 4) and how many registered views each used.

    N (n, 3, 3), if given, maps pixels to a normalised frame per image for
    conditioning; P is in pixels either way.
    """
    if registered is None:
        registered = np.all(np.isfinite(P), axis=(1, 2))
    m = np.flatnonzero(registered[tracks.image])
    Pn = P if N is None else N @ P
    Pn = Pn / np.maximum(np.linalg.norm(Pn, axis=(1, 2), keepdims=True), 1e-300)
    A = np.zeros((tracks.n_tracks, 16))
    for lo in range(0, len(m), CHUNK):  # the normal matrices' sums, a bounded number of observations at a time
        obs = m[lo:lo + CHUNK]
        A += _normal_rows(Pn, tracks.image[obs], tracks.track[obs], tracks.xy[obs], N, tracks.n_tracks)
    X = split_map(_smallest_eigenvector, A.reshape(-1, 4, 4))
    views = np.bincount(tracks.track[m], minlength=tracks.n_tracks)
    return X, views


def _smallest_eigenvector(M: np.ndarray) -> np.ndarray:
    return np.linalg.eigh(M)[1][:, :, 0]


def _normal_rows(Pn: np.ndarray, img: np.ndarray, trk: np.ndarray, xy: np.ndarray, N: np.ndarray | None,
                 n_tracks: int) -> np.ndarray:
    """(n_tracks, 16) sums of the observations' DLT rows' outer products, per track."""
    x = xy if N is None else (np.einsum("kij,kj->ki", N[img], np.c_[xy, np.ones(len(xy))]))[:, :2]
    Po = Pn[img]
    r1 = x[:, 0:1] * Po[:, 2] - Po[:, 0]
    r2 = x[:, 1:2] * Po[:, 2] - Po[:, 1]
    r1 /= np.maximum(np.linalg.norm(r1, axis=1, keepdims=True), 1e-300)
    r2 /= np.maximum(np.linalg.norm(r2, axis=1, keepdims=True), 1e-300)
    outer = (r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :]).reshape(-1, 16)
    A = np.empty((n_tracks, 16))
    for k in range(16):  # 16 bincounts: vectorised over observations
        A[:, k] = np.bincount(trk, weights=outer[:, k], minlength=n_tracks)
    return A


def to_euclidean(Xh: np.ndarray) -> np.ndarray:
    """Inhomogeneous points; points at infinity become NaN."""
    w = Xh[:, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / w
    X[np.abs(w[:, 0]) < 1e-12 * np.linalg.norm(Xh[:, :3], axis=1)] = np.nan
    return X


def depths(P: np.ndarray, Xh: np.ndarray, image: np.ndarray, track: np.ndarray) -> np.ndarray:
    """Signed depth of each observation: positive in front of a metric camera P = K R [I | -C]."""
    A = P[:, :, :3]
    with np.errstate(invalid="ignore"):  # unregistered cameras are NaN
        scale = np.sign(np.linalg.det(A)) / np.maximum(np.linalg.norm(A[:, 2], axis=1), 1e-300)
    row = P[:, 2] * scale[:, None]  # per camera, so that an observation gathers 4 numbers, not 12

    def part(s: slice) -> np.ndarray:
        X = Xh[track[s]]
        return np.sign(X[:, 3]) * np.einsum("kj,kj->k", row[image[s]], X)
    return in_chunks(part, len(image))


def reprojection_distances(P: np.ndarray, Xh: np.ndarray, image: np.ndarray, track: np.ndarray,
                           xy: np.ndarray) -> np.ndarray:
    """Pixel distance of each observation from its point's projection (P in pixels, Xh homogeneous points),
    in chunks: gathered for all observations at once, each one's camera and point take 128 bytes, 1.2 GiB
    for the 9.7 million of the 2000-camera benchmark scene (at 1000 cameras the recovery stage's peak)."""
    def part(s: slice) -> np.ndarray:
        x = np.einsum("kij,kj->ki", P[image[s]], Xh[track[s]])
        return np.linalg.norm(x[:, :2] / x[:, 2:] - xy[s], axis=1)
    return in_chunks(part, len(image))


def in_chunks(f, n: int) -> np.ndarray:
    """`f(s)` over consecutive slices s of range(n), CHUNK long, joined: per-observation work in bounded memory."""
    return np.concatenate([f(slice(lo, lo + CHUNK)) for lo in range(0, n, CHUNK)]) if n else f(slice(0, 0))
