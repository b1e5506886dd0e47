"""Two-view geometry of one image pair: E (calibrated) or F, by robust estimation.

One pure function per pair, so a process pool (or a cluster) can run pairs
independently. Convention: x_i^T F x_j = 0 for the pair (i, j).

OpenCV's MAGSAC++ (USAC_MAGSAC) finds the model and its inliers. Plain
RANSAC returns the model of the best minimal sample unrefined: on synthetic
forward motion with 0.5 px noise its translation directions were off by
1-3 degrees, against 0.03-0.2 degrees for MAGSAC++, at the same speed. Then a
minimal-parameter refinement of the Sampson error with a Cauchy loss (scale:
half the inlier threshold) polishes the model: with 10 % wrong matches in
forward motion, the few wrong matches that fall near their epipolar lines
pulled MAGSAC++'s translation off by 1.8 degrees (median over pairs); the
refinement brings it to 0.55 degrees (oracle: 0.17 degrees).

The refinement sees every match near MAGSAC++'s model (within REFINE_GATE
inlier thresholds), not only MAGSAC++'s inliers: a set cut at about two
noise deviations from a model that is off keeps the matches that agree with
it, and pulls the refinement back towards it. On 60 pairs of a synthetic
300-frame KITTI window (0.5 px noise) the rotations refined on MAGSAC++'s
inliers were 0.039 degrees off (median), 0.014 after a second refinement
on the new inliers and 0.010 after a third; one refinement on every
putative match ends at 0.009. With the gate, on 300 pairs of the window,
0.012 against 0.039. On 455 pairs of real KITTI 06 (frames 0-50, against
its poses) it took them from 0.031 to 0.028 degrees, the same for gates of
2 to 10 thresholds or none.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..geometry import rotation_about, sampson, skew

# Matches refined on, in inlier thresholds from the robust model: wide against the noise (the threshold
# is 2-3 of its deviations) and the model's own error, so that the start does not choose its support;
# the Cauchy loss weighs what is left far out at under 1/60.
REFINE_GATE = 4.0


def _normalise(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (x - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def _tangent(v: np.ndarray) -> np.ndarray:
    a = np.cross(v, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.1:
        a = np.cross(v, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(v, a)])


def _rot(p: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(p)
    return np.eye(3) if a < 1e-300 else rotation_about(p, a)


def refine_essential(E: np.ndarray, xi: np.ndarray, xj: np.ndarray, scale: float) -> np.ndarray:
    """E = [t]x R refined on 5 parameters (rotation, direction of t) with a Cauchy loss."""
    U, _, Vt = np.linalg.svd(E)
    t0 = U[:, 2]
    R0 = U @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]) @ Vt
    B = _tangent(t0)

    def model(p):
        t = t0 + p[3:] @ B
        return skew(t / np.linalg.norm(t)) @ _rot(p[:3]) @ R0

    r = least_squares(lambda p: sampson(model(p), xi, xj), np.zeros(5), loss="cauchy", f_scale=scale, max_nfev=50)
    Er = model(r.x)
    return Er / np.linalg.norm(Er)


def refine_fundamental(F: np.ndarray, xi: np.ndarray, xj: np.ndarray, scale: float) -> np.ndarray:
    """F = U diag(1, s, 0) V^T refined on 7 parameters with a Cauchy loss (coordinates pre-normalised)."""
    mi, mj = xi.mean(0), xj.mean(0)
    si = np.sqrt(2) / max(np.sqrt(((xi - mi) ** 2).sum(1)).mean(), 1e-12)
    sj = np.sqrt(2) / max(np.sqrt(((xj - mj) ** 2).sum(1)).mean(), 1e-12)
    Ni = np.array([[si, 0, -si * mi[0]], [0, si, -si * mi[1]], [0, 0, 1]])
    Nj = np.array([[sj, 0, -sj * mj[0]], [0, sj, -sj * mj[1]], [0, 0, 1]])
    Fn = np.linalg.inv(Ni).T @ F @ np.linalg.inv(Nj)
    U, s, Vt = np.linalg.svd(Fn)
    U *= np.sign(np.linalg.det(U))
    Vt *= np.sign(np.linalg.det(Vt))
    yi, yj = (xi - mi) * si, (xj - mj) * sj

    def model(p):
        return (U @ _rot(p[:3])) @ np.diag([1.0, s[1] / s[0] * np.exp(p[6]), 0.0]) @ (_rot(p[3:6]) @ Vt)

    r = least_squares(lambda p: sampson(model(p), yi, yj), np.zeros(7), loss="cauchy",
                      f_scale=scale * 0.5 * (si + sj), max_nfev=50)
    Fr = Ni.T @ model(r.x) @ Nj
    return Fr / np.linalg.norm(Fr)


def estimate_pair(xi: np.ndarray, xj: np.ndarray, Ki: np.ndarray | None, Kj: np.ndarray | None,
                  threshold_px: float = 1.0, confidence: float = 0.9999, seed: int = 0,
                  max_iters: int = 10000, refine: bool = True):
    """Robustly fit the pair's tensor to matched pixels xi <-> xj.

    Returns (F, E, inlier_mask), E None when uncalibrated, or None when no
    model is found. F and E have unit Frobenius norm. Inliers are the matches
    within `threshold_px` (Sampson distance) of the refined model.

    An error inside OpenCV's estimator counts as no model: MAGSAC++ can fail
    an internal assertion (`!model.empty()` in usac/estimator.cpp) on some
    CPUs for inputs where it finds nothing, and one pair must not end a run.
    """
    if len(xi) < 8:
        return None
    try:
        return _estimate(xi, xj, Ki, Kj, threshold_px, confidence, seed, max_iters, refine)
    except cv2.error:
        return None


def _estimate(xi, xj, Ki, Kj, threshold_px, confidence, seed, max_iters, refine):
    cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
    xi = np.ascontiguousarray(xi, dtype=np.float64)
    xj = np.ascontiguousarray(xj, dtype=np.float64)
    if Ki is not None and Kj is not None:
        ni, nj = _normalise(xi, Ki), _normalise(xj, Kj)
        f = 0.25 * (Ki[0, 0] + Ki[1, 1] + Kj[0, 0] + Kj[1, 1])
        E, mask = cv2.findEssentialMat(nj, ni, np.eye(3), method=cv2.USAC_MAGSAC, prob=confidence,
                                       threshold=threshold_px / f, maxIters=max_iters)
        if E is None or E.shape != (3, 3) or mask is None or mask.sum() < 8:
            return None
        E = E / np.linalg.norm(E)
        m = mask.ravel().astype(bool)
        if refine:
            near = np.abs(sampson(E, ni, nj)) * f < REFINE_GATE * threshold_px
            E = refine_essential(E, ni[near], nj[near], 0.5 * threshold_px / f)
            m = np.abs(sampson(E, ni, nj)) * f < threshold_px
        F = np.linalg.inv(Ki).T @ E @ np.linalg.inv(Kj)
        return F / np.linalg.norm(F), E, m
    F, mask = cv2.findFundamentalMat(xj, xi, cv2.USAC_MAGSAC, threshold_px, confidence, max_iters)
    if F is None or F.shape != (3, 3) or mask is None or mask.sum() < 8:
        return None
    F = F / np.linalg.norm(F)
    m = mask.ravel().astype(bool)
    if refine:
        near = np.abs(sampson(F, xi, xj)) < REFINE_GATE * threshold_px
        F = refine_fundamental(F, xi[near], xj[near], 0.5 * threshold_px)
        m = np.abs(sampson(F, xi, xj)) < threshold_px
    return F, None, m
