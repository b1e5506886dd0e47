"""Two-view estimation: a model from clean matches, and no crash when OpenCV's estimator fails."""

import cv2
import numpy as np

from core.frontend import twoview
from core.geometry import rotation_about, rotation_angle_deg, skew
from core.poses import relative_poses
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _pair(rng, n=200):
    X = np.c_[rng.uniform(-5, 5, (n, 2)), rng.uniform(8, 20, n)]
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    xi = (X @ K.T)[:, :2] / X[:, 2:]
    Xj = X - [1.0, 0.1, 0.3]
    xj = (Xj @ K.T)[:, :2] / Xj[:, 2:]
    return xi, xj, K


def test_a_clean_pair_gives_its_fundamental_matrix():
    xi, xj, K = _pair(np.random.default_rng(0))
    F, E, inliers = twoview.estimate_pair(xi, xj, None, None)
    assert E is None and inliers.all()
    assert np.abs(twoview.sampson(F, xi, xj)).max() < 1e-6


def _forward_pair(rng, n=2000):
    """Forward motion (1 m on, 1 degree of turn) with 0.5 px noise and 10 % wrong matches, and its R_ij, t_ij."""
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    X = np.c_[rng.uniform(-15, 15, n), rng.uniform(-2, 2, n), rng.uniform(5, 60, n)]
    R, C = rotation_about(np.array([0.0, 1, 0]), np.radians(1.0)), np.array([0.05, 0.0, 1.0])
    xi = (X @ K.T)[:, :2] / X[:, 2:] + rng.normal(0, 0.5, (n, 2))
    Xj = (X - C) @ R.T
    xj = (Xj @ K.T)[:, :2] / Xj[:, 2:] + rng.normal(0, 0.5, (n, 2))
    wrong = rng.random(n) < 0.1
    xj[wrong] = rng.uniform([0, 0], [1200, 360], (wrong.sum(), 2))
    return xi, xj, K, R.T, -C, ~wrong


def _rotation_error(E, xi, xj, K, R_ij):
    ni, nj = twoview._normalise(xi, K), twoview._normalise(xj, K)
    R, _, _ = relative_poses(E[None], np.zeros(len(ni), int), np.c_[ni, np.ones(len(ni))], np.c_[nj, np.ones(len(nj))])
    return rotation_angle_deg(R_ij.T @ R[0])


def test_the_refined_rotation_is_near_that_refined_from_the_truth():
    """MAGSAC++'s inliers, cut near its own model, pulled the refinement back to it (6 times the oracle's error)."""
    ours, oracle = [], []
    for seed in range(8):
        xi, xj, K, R_ij, t_ij, right = _forward_pair(np.random.default_rng(seed))
        _, E, inliers = twoview.estimate_pair(xi, xj, K, K, seed=seed)
        ours.append(_rotation_error(E, xi[inliers], xj[inliers], K, R_ij))
        ni, nj = twoview._normalise(xi[right], K), twoview._normalise(xj[right], K)
        E_true = skew(t_ij) @ R_ij
        E_oracle = twoview.refine_essential(E_true / np.linalg.norm(E_true), ni, nj, 0.5 / K[0, 0])
        oracle.append(_rotation_error(E_oracle, xi[right], xj[right], K, R_ij))
    assert np.median(ours) < 2.0 * np.median(oracle)


def _failing(*args, **kwargs):
    raise cv2.error("OpenCV(5.1.0) usac/estimator.cpp:418: error: (-215:Assertion failed) !model.empty()")


def test_an_estimator_error_is_a_pair_without_model(monkeypatch):
    xi, xj, K = _pair(np.random.default_rng(1))
    monkeypatch.setattr(twoview.cv2, "findFundamentalMat", _failing)
    monkeypatch.setattr(twoview.cv2, "findEssentialMat", _failing)
    assert twoview.estimate_pair(xi, xj, None, None) is None
    assert twoview.estimate_pair(xi, xj, K, K) is None


def test_a_measurement_where_every_estimate_fails_is_counted_not_raised(monkeypatch):
    monkeypatch.setattr(twoview.cv2, "findFundamentalMat", _failing)
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=400, seed=0))
    g = measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=False, seed=0))
    assert len(g.pairs) == 0 and g.info["n_pairs_tried"] > 0
