"""Camera rotations from the relative rotations of every verified pair (robust rotation averaging).

Stitching composes the triplets' rotations along a tree of triplets, and the
triplets see only the averaged tensors of the cover's pairs. Along a long
sequence the result drifts: on 500 synthetic KITTI-trajectory cameras the
stitched rotations were 0.42 deg off on average, and the centres, solved
with the rotations held fixed (recovery/positions.py), came out 133 m off.
The relative rotations of all verified pairs of the viewing graph, decomposed
from their own essential matrices, were 0.04 deg off (median); averaged
together they gave rotations 0.04 deg off (the averaged tensors of the
cover's triplets gave 0.10 deg per pair), and on 45 cameras the centres
solved with them came within 5 mm before bundle adjustment.

The averaging is iteratively reweighted least squares on the Lie algebra
(Chatterjee and Govindu, "Robust relative rotation averaging", 2018): with
R_i <- R_i exp([x_i]), a measurement R_a ~ M R_b asks x_a - x_b = log(R_a^T M R_b),
a sparse 3n x 3n system with one camera held fixed. It starts from the
stitched rotations, and a Cauchy weight on each residual angle keeps a wrong
relative rotation (an outlier tensor) from pulling its cameras.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, diags
from scipy.sparse.linalg import splu

from ..geometry import rotation_about


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (k, 3) of rotation matrices (k, 3, 3), for angles below pi."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    small = theta < 1e-6
    factor = np.where(small, 0.5 + theta ** 2 / 12.0, theta / (2.0 * np.sin(np.where(small, 1.0, theta))))
    return factor[:, None] * w


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (k, 3, 3) of rotation vectors (k, 3); the zero vector gives the identity."""
    theta = np.linalg.norm(w, axis=1)
    return rotation_about(np.where(theta[:, None] > 0, w, [1.0, 0.0, 0.0]), theta)


def average_rotations(R: np.ndarray, a: np.ndarray, b: np.ndarray, M: np.ndarray, fixed: int = 0,
                      iterations: int = 30, tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3), camera from world, that best agree with R_a ~ M_k R_b for each k.

    `R` is the start and camera `fixed` keeps its rotation (the gauge).
    Returns the rotations and each measurement's residual angle (radians).
    A camera that no measurement reaches keeps its start.
    """
    n, e = len(R), len(a)
    R = R.copy()
    if e == 0:
        return R, np.zeros(0)
    A = coo_matrix((np.tile([1.0, -1.0], e), (np.repeat(np.arange(e), 2), np.ravel(np.c_[a, b]))),
                   shape=(e, n)).tocsc()
    free = np.flatnonzero(np.arange(n) != fixed)
    A = A[:, free]
    for _ in range(iterations):
        omega = so3_log(np.swapaxes(R[a], 1, 2) @ M @ R[b])
        angle = np.linalg.norm(omega, axis=1)
        sigma = max(1.4826 * float(np.median(angle)), 1e-12)
        w = 1.0 / (1.0 + (angle / (2.0 * sigma)) ** 2)
        N = (A.T @ diags(w) @ A).tocsc()
        # a faint pull to zero keeps a camera without measurements where it is
        N = N + diags(np.full(N.shape[0], 1e-9 * max(float(N.diagonal().max()), 1e-300)))
        x = np.zeros((n, 3))
        x[free] = splu(N).solve(A.T @ (w[:, None] * omega))
        R = R @ so3_exp(x)
        if np.max(np.linalg.norm(x, axis=1)) < tol:
            break
    angle = np.linalg.norm(so3_log(np.swapaxes(R[a], 1, 2) @ M @ R[b]), axis=1)
    return R, angle
