"""How collinear the camera centres of a triplet are, from its pairwise tensors alone.

Two measures, both computed from epipoles (so no cameras are needed yet):

- `epipole_ratio` (the reference measure): in each image, the distance
  between the two epipoles divided by their mean distance to that image's
  own principal point; the minimum over the three images. Collinear
  centres project to one point, so the ratio is 0.
- `angle_cos`: the largest |cos| of the angle between the two translation
  directions at a vertex. The direction to another camera is the ray
  through its epipole, K^-1 e. With K known this is exact; without it a
  pseudo-calibration (focal = the image's long side, principal point as
  given) keeps the measure well-behaved for forward motion, where both
  epipoles sit near the principal point and the ratio above explodes.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _null_left(F):
    u, _, _ = np.linalg.svd(F)
    return u[..., :, 2]


def _null_right(F):
    _, _, vt = np.linalg.svd(F)
    return vt[..., 2, :]


def triplet_epipoles(F: np.ndarray, tp: np.ndarray) -> np.ndarray:
    """Epipoles (m, 3 images, 2 others, 3) of sorted triplets from pixel F blocks.

    tp (m, 3) indexes F for pairs (ab, ac, bc); x_a^T F_ab x_b = 0, so the
    epipole of b in image a is the left null vector of F_ab and the epipole
    of a in image b its right null vector.
    """
    Fab, Fac, Fbc = F[tp[:, 0]], F[tp[:, 1]], F[tp[:, 2]]
    e = np.stack([
        np.stack([_null_left(Fab), _null_left(Fac)], 1),   # image a: of b, of c
        np.stack([_null_right(Fab), _null_left(Fbc)], 1),  # image b: of a, of c
        np.stack([_null_right(Fac), _null_right(Fbc)], 1),  # image c: of a, of b
    ], 1)
    return e


def epipole_ratio(e: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """Reference measure from epipoles e (m, 3, 2, 3) and principal points pp (m, 3, 2)."""
    w = e[..., 2]
    w = np.where(np.abs(w) < _EPS * np.linalg.norm(e, axis=-1), _EPS * np.sign(w + (w == 0)), w)
    x = e[..., :2] / w[..., None]
    d12 = np.linalg.norm(x[:, :, 0] - x[:, :, 1], axis=-1)
    dpp = 0.5 * (np.linalg.norm(x[:, :, 0] - pp, axis=-1) + np.linalg.norm(x[:, :, 1] - pp, axis=-1))
    r = d12 / np.maximum(dpp, 1e-300)
    return r.min(axis=1)


def angle_cos(e: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    """max |cos| over vertices of the angle between the rays K^-1 e (Kinv (m, 3, 3, 3))."""
    r = np.einsum("mcij,mckj->mcki", Kinv, e)
    r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-300)
    c = np.abs(np.sum(r[:, :, 0] * r[:, :, 1], axis=-1))
    return c.max(axis=1)


def pseudo_intrinsics(sizes: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """A stand-in K per image when none is known: focal = long side, the given principal point."""
    f = sizes.max(axis=1)
    K = np.zeros((len(sizes), 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, :2, 2] = pp
    K[:, 2, 2] = 1.0
    return K
