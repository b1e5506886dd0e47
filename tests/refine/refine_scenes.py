"""Synthetic bundle-adjustment problems shared by the refine tests and benchmarks.

Ground truth comes from `core.synthetic.make_scene`. A projective start is the
truth seen through a random projective transform H (cameras P H, points
H^-1 X) plus noise on the cameras, with points re-triangulated from the noisy
cameras, which is what the averaging stages hand to the adjustment.
"""

from __future__ import annotations

import numpy as np

from core.tracks import Tracks
from core.synthetic import Scene, SceneOptions, make_scene


def tracks_from_scene(scene: Scene, noise_px: float, rng, visible: np.ndarray | None = None) -> Tracks:
    """Tracks of every visible point, pixel noise of std noise_px per axis."""
    vis = scene.visible if visible is None else visible
    x = scene.project()
    cam, pt = np.nonzero(vis.T)[::-1]  # sorted by point, then camera
    keep = np.bincount(pt, minlength=vis.shape[1]) >= 2
    m = keep[pt]
    cam, pt = cam[m], pt[m]
    remap = -np.ones(vis.shape[1], int)
    remap[keep] = np.arange(int(keep.sum()))
    xy = x[cam, pt] + rng.normal(scale=noise_px, size=(len(cam), 2))
    return Tracks(remap[pt], cam, np.arange(len(cam)), xy, int(keep.sum())), np.flatnonzero(keep)


def sphinx_like_visibility(scene: Scene, rng, mean_length: float = 4.5) -> np.ndarray:
    """Each point seen in a run of consecutive cameras (ring order), of a length
    drawn like the Sphinx track file's (mean 4.5, many 2- and 3-view tracks)."""
    n, N = scene.visible.shape
    L = np.clip(rng.geometric(1.0 / (mean_length - 1.0), size=N) + 1, 2, n)
    start = rng.integers(0, n, size=N)
    offs = np.arange(n)[None, :]
    cams = (start[:, None] + offs) % n
    vis = np.zeros((n, N), bool)
    sel = offs < L[:, None]
    vis[cams[sel], np.nonzero(sel)[0]] = True
    return vis & scene.visible


def random_projective(rng, strength: float = 0.3) -> np.ndarray:
    """A random well-conditioned 4x4 projective transform."""
    while True:
        H = np.eye(4) + strength * rng.normal(size=(4, 4))
        if np.linalg.cond(H) < 20:
            return H


def triangulate_dlt(P: np.ndarray, tracks: Tracks) -> np.ndarray:
    """Plain DLT in pixels with row normalisation (the tests' own, independent of the module)."""
    Po = P[tracks.image] / np.linalg.norm(P[tracks.image], axis=(1, 2), keepdims=True)
    x = tracks.xy / 1000.0
    Po = Po.copy()
    Po[:, :2] /= 1000.0
    r1 = x[:, 0:1] * Po[:, 2] - Po[:, 0]
    r2 = x[:, 1:2] * Po[:, 2] - Po[:, 1]
    A = np.zeros((tracks.n_tracks, 4, 4))
    outer = r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :]
    np.add.at(A, tracks.track, outer)
    return np.linalg.eigh(A)[1][:, :, 0]


def projective_start(scene: Scene, tracks: Tracks, rng, camera_noise: float = 1e-3, strength: float = 0.3,
                     H: np.ndarray | None = None):
    """(P0, X0, H): cameras P H with relative noise, points re-triangulated from them."""
    H = random_projective(rng, strength) if H is None else H
    P = scene.P @ H
    P /= np.linalg.norm(P, axis=(1, 2), keepdims=True)
    # noise relative to each camera's entries, in a frame where the image is ~unit size
    s = scene.sizes.max(axis=1)
    N = np.zeros((len(P), 3, 3))
    N[:, 0, 0] = N[:, 1, 1] = 1.0 / s
    N[:, 2, 2] = 1.0
    Pn = N @ P
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    Pn = Pn + camera_noise * rng.normal(size=Pn.shape)
    P0 = np.linalg.inv(N) @ Pn
    X0 = triangulate_dlt(P0, tracks)
    return P0, X0, H


def sphinx_sized(seed: int = 0, noise_px: float = 1.0, camera_noise: float = 1e-3, layout: str = "ring",
                 n_cameras: int = 70, n_points: int = 32668):
    """A ring (or random) scene of the Sphinx file's size: 70 cameras, 32668 points,
    ~148k observations, and its projective start."""
    rng = np.random.default_rng(seed)
    scene = make_scene(SceneOptions(layout=layout, n_cameras=n_cameras, n_points=n_points, seed=seed))
    vis = sphinx_like_visibility(scene, rng)
    tracks, kept = tracks_from_scene(scene, noise_px, rng, vis)
    P0, X0, H = projective_start(scene, tracks, rng, camera_noise)
    return scene, tracks, kept, P0, X0, H
