"""Pair poses with a known rotation, and the check that keeps a centre re-solve from clumping cameras."""

import numpy as np
import pytest

from core.geometry import rotation_about, rotation_angle_deg, skew
from core.poses import relative_poses
from core.solver import SHAPE_FACTOR, triplet_shape_change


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


def _chain_triplets(C):
    """Consecutive and skip-one triplets of a chain, with their own centres (each in its own frame and scale)."""
    n = len(C)
    tri = np.array([(i, i + 1, i + 2) for i in range(n - 2)] + [(i, i + 1, i + 3) for i in range(n - 3)])
    rng = np.random.default_rng(1)
    frames = [rotation_about(rng.normal(size=3), rng.uniform(0, np.pi)) for _ in tri]
    local = np.stack([rng.uniform(0.2, 5.0) * (C[t] - C[t[0]]) @ Q.T + rng.normal(size=3) for t, Q in zip(tri, frames)])
    return tri, local


def test_clumped_centres_are_refused_and_drift_is_not():
    n = 60
    C = np.c_[np.zeros(n), np.zeros(n), np.arange(n, dtype=float)]
    ids = np.arange(n)
    tri, local = _chain_triplets(C)
    drift = C * np.exp(np.linspace(0, 0.5, n))[:, None]  # the scale drifts by 65 % along the chain
    assert 1.0 < triplet_shape_change(tri, local, ids, 7.0 * drift) < 1.1  # a drift keeps shapes
    clumped = C.copy()
    clumped[:10] = clumped[10] - 0.01 * (10 - np.arange(10))[:, None] * np.array([0, 0, 1.0])
    assert triplet_shape_change(tri, local, ids, clumped) > SHAPE_FACTOR
    onto_one_point = C.copy()
    onto_one_point[20:30] = C[25]
    assert triplet_shape_change(tri, local, ids, onto_one_point) > SHAPE_FACTOR


def test_the_true_centres_pass_with_each_triplet_in_its_own_frame():
    """The reference is the triplets' own geometry, whatever their frames and scales, not a stitched model
    (which may have misplaced the cameras that the re-solve puts right)."""
    n = 60
    C = np.c_[np.zeros(n), np.zeros(n), np.arange(n, dtype=float)]
    tri, local = _chain_triplets(C)
    assert triplet_shape_change(tri, local, np.arange(n), C) == pytest.approx(1.0, abs=1e-12)
    # virtual nodes (ids not among the registered images) are left out of the check
    assert triplet_shape_change(np.r_[tri, [[0, 1, 99]]], np.r_[local, local[:1]], np.arange(n), C) == pytest.approx(1.0, abs=1e-12)
