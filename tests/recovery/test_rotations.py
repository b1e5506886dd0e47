"""Rotation averaging over the relative rotations of a sequence's pairs: exact, bounded, robust."""

import numpy as np

from core.evaluate import rotation_angle_deg
from core.recovery.rotations import average_rotations, so3_exp, so3_log


def _sequence(n=300, neighbours=4, seed=0):
    rng = np.random.default_rng(seed)
    R = so3_exp(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0))  # a slowly turning camera
    i = np.concatenate([np.arange(n - k) for k in range(1, neighbours + 1)])
    j = np.concatenate([np.arange(k, n) for k in range(1, neighbours + 1)])
    return rng, R, i, j, R[i] @ np.swapaxes(R[j], 1, 2)  # R_ij = R_i R_j^T


def _start(rng, R, degrees):
    """A start that drifts like rotations composed along a chain."""
    drift = so3_exp(np.cumsum(rng.normal(0, np.deg2rad(degrees), (len(R), 3)), axis=0))
    S = drift @ R
    return S @ np.swapaxes(S[:1], 1, 2) @ R[:1]  # camera 0 right: it is the gauge


def _errors(A, B):
    return rotation_angle_deg(A @ np.swapaxes(B, 1, 2))


def test_log_and_exp_are_inverse():
    w = np.random.default_rng(1).normal(0, 1, (100, 3))
    w = w / np.linalg.norm(w, axis=1, keepdims=True) * np.random.default_rng(2).uniform(0, 3.0, (100, 1))
    assert np.abs(so3_log(so3_exp(w)) - w).max() < 1e-12


def test_noise_free_rotations_are_recovered_exactly():
    rng, R, i, j, Rij = _sequence()
    out, residual = average_rotations(_start(rng, R, 0.3), i, j, Rij)
    assert _errors(out, R).max() < 1e-9
    assert residual.max() < 1e-10


def test_noise_and_wrong_pairs_leave_a_bounded_error():
    """0.1 deg noise on every pair and 10 % of the pairs replaced by random rotations."""
    rng, R, i, j, Rij = _sequence(seed=3)
    noisy = so3_exp(rng.normal(0, np.deg2rad(0.1) / np.sqrt(3), (len(i), 3))) @ Rij
    wrong = rng.random(len(i)) < 0.1
    noisy[wrong] = so3_exp(rng.normal(0, 1.0, (wrong.sum(), 3)))
    start = _start(rng, R, 0.3)
    out, _ = average_rotations(start, i, j, noisy)
    consecutive = _errors(out[1:] @ np.swapaxes(out[:-1], 1, 2), R[1:] @ np.swapaxes(R[:-1], 1, 2))
    assert np.median(consecutive) < 0.1  # measured: 0.045 deg, below the noise of one pair
    assert _errors(out, R).mean() < 0.3  # measured: 0.10 deg, from a start 6.3 deg off
