"""Two-view estimation: a model from clean matches, and no crash when OpenCV's estimator fails."""

import cv2
import numpy as np

from core.frontend import twoview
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
