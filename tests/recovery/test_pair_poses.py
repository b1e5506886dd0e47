"""Pair poses with a known rotation, and the check that keeps a centre re-solve from clumping cameras."""

import numpy as np

from core.geometry import rotation_about, rotation_angle_deg, skew
from core.recovery.euclidean import relative_poses
from core.solver import _keeps_local_baselines


def _forward_pair(rng, k=200):
    """Camera j at the origin, camera i 1 m ahead of it (x_i^T E x_j = 0, E = [t]x R, t = R_i (C_i - C_j))."""
    R = rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(1.0))
    C_i = np.array([0.0, 0.0, 1.0])
    X = np.c_[rng.uniform(-6, 6, (k, 2)), rng.uniform(8, 40, k)]
    xj = X / X[:, 2:]
    ci = (X - C_i) @ R.T
    xi = ci / ci[:, 2:]
    t = R @ C_i
    return R, t / np.linalg.norm(t), xi, xj


def test_a_known_rotation_is_kept_and_decides_the_sign_of_t():
    """Forward motion with E's rotation 2 degrees off: cheirality under the wrong rotation is a coin
    flip (measured on a 45-camera KITTI trajectory: 50.5 % of the points in front); under the known one
    it is clear."""
    rng = np.random.default_rng(0)
    R, t, xi, xj = _forward_pair(rng)
    R_off = rotation_about(np.array([1.0, 0.0, 0.0]), np.radians(2.0)) @ R
    E = skew(t) @ R_off
    owner = np.zeros(len(xi), int)
    R_got, t_got, front = relative_poses(E[None], owner, xi, xj, known_R=R[None])
    assert rotation_angle_deg(R_got[0].T @ R) < 1e-9
    assert t_got[0] @ t > 0.999 and front[0] > 0.9
    # pairs without a known rotation (NaN) keep E's own
    R_own, _, _ = relative_poses(E[None], owner, xi, xj, known_R=np.full((1, 3, 3), np.nan))
    assert rotation_angle_deg(R_own[0].T @ R_off) < 1e-6


def test_clumped_centres_are_refused_and_drift_is_not():
    n = 60
    C = np.c_[np.zeros(n), np.zeros(n), np.arange(n, dtype=float)]
    ids = np.arange(n)
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))])
    drift = C * np.exp(np.linspace(0, 0.5, n))[:, None]  # the scale drifts by 65 % along the chain
    assert _keeps_local_baselines(pairs, ids, C, 7.0 * drift)
    clumped = C.copy()
    clumped[:10] = clumped[10] - 0.01 * (10 - np.arange(10))[:, None] * np.array([0, 0, 1.0])
    assert not _keeps_local_baselines(pairs, ids, C, clumped)
