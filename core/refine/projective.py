"""Projective bundle adjustment for the uncalibrated path.

Minimises the robust (Huber) reprojection error in pixels over projective
cameras P_i (3x4, 12 entries) and homogeneous points X_j (4 entries).

Why it is built this way:

- Gauges. A projective camera and a homogeneous point are defined up to
  scale. Both live on unit spheres (|P_i|_F = 1, |X_j| = 1) and every step is
  taken in the tangent space of the sphere (11 parameters per camera, 3 per
  point), through a Householder basis. This removes the per-camera and
  per-point scale gauges exactly, so the normal equations are singular only
  in the 15-dimensional projective gauge of the whole scene, which the
  Levenberg-Marquardt damping takes care of.
- Points near infinity. A projective frame can put the plane at infinity
  anywhere, even through the scene. Homogeneous points on the sphere have no
  singularity there, unlike inhomogeneous (x, y, z) points, which the
  reference code used.
- Conditioning. Each image is mapped by Hartley's isotropic normalisation T_i
  (centroid at 0, mean distance sqrt 2) and the world by a similarity that
  centres and scales the finite points. Because T_i is isotropic, the pixel
  residual is exactly the normalised residual divided by T_i's scale, so the
  cost stays in pixels while the numbers stay near 1.
- Solver. Levenberg-Marquardt with analytic Jacobians, Huber weights (IRLS:
  the quadratic model majorises the Huber cost, so the gain ratio is safe),
  Marquardt's diagonal damping and Nielsen's damping update; the first round
  follows a graduated Huber schedule (see ProjectiveBAOptions.graduated).
  Points are eliminated by the Schur complement. The reduced camera system
  (11 n square) is dense for the scene sizes of this project (n up to a few
  hundred) and solved by Cholesky; past DENSE_LIMIT unknowns it is assembled
  sparse (only camera pairs that share points) and factorised by SuperLU.
  Its blocks come from one BLAS product per pair of cameras that share
  points, which measured 3x faster than a block-sparse (BSR) product and 13x
  faster than stacked per-observation-pair products on a Sphinx-sized
  problem. Listing the pairs of observations costs memory and time with the
  square of the tracks' lengths, so past MAX_OBSERVATION_PAIRS the joint
  solve sees fewer views of each long track and the points are then refined
  alone on all of them. Everything per observation or per point is batched
  numpy; the
  only Python loops run over cameras, camera pairs and iterations.
- Measured alternatives (tests/refine/bench_projective.py, 20 cameras, 5000
  points): this solver 0.9 s to 1.05 px; scipy.optimize.least_squares (trf,
  lsmr, sparse analytic Jacobian) 47 s and 500 evaluations to 1.48 px, its
  inexact steps stalling on the gauge-deficient system; pyceres with a Python
  cost function per observation (DENSE_SCHUR) 8.3 s, and 713 s without
  converging at the Sphinx size, the per-residual Python callbacks dominating.

`schur_levenberg_marquardt` is model-agnostic: `core.refine.selfcalib` uses it
for the Euclidean refinement of the focal length (with global parameters).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import scipy.linalg
from scipy.sparse import bsr_matrix, csr_matrix

from ..errors import Cancelled, InputError
from ..tracks import Tracks, largest_view_cap, spread_views

_log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------
# options and result


@dataclass(frozen=True)
class ProjectiveBAOptions:
    """Settings of the projective bundle adjustment.

    huber_px: the Huber threshold on the pixel length of a residual. 1.5 px.
        Measured on the Sphinx-sized benchmark (1 px noise per axis): camera
        accuracy 0.577 / 0.560 / 0.554 px for 1 / 1.5 / 2 px against 0.551 for
        least squares, and with 2% (5%) gross outliers 0.583 / 0.567 / 0.560
        (0.601 / - / 0.579) against 1.33 for least squares. About 2 sigma is
        best; real features have sigma 0.3-1 px (the reference reports mean
        errors of 0.2-0.75 px), so 1.5 px is 1.5-5 sigma: within 2% of least
        squares on inliers, with a bounded pull from any mismatch. (The
        reference used Ceres' HuberLoss(0.1) in its own units.)
    min_track_length: tracks seen in fewer registered images are left out of
        the adjustment and re-triangulated against the refined cameras
        afterwards. 3, as the reference: a 2-view track adds 4 equations and 3
        unknowns, so it constrains the cameras through one epipolar equation
        only, and two-view matches are the least verified. Measured on the
        Sphinx-sized benchmark: 3 gives the same accuracy as 2 (0.713 px over
        all observations, 0.577 px on tracks of 5+ views) in 20 s instead of
        27 s, and with 2% outliers 24.6 s instead of 51 s.
    rounds: adjustment rounds; between two rounds, observations whose error
        exceeds outlier_px are dropped (the reference ran two rounds).
    outlier_px: 4 px. An inlier with sigma = 1 px exceeds it with probability
        exp(-8) = 3e-4 (Rayleigh tail), so only real mismatches go.
    max_iterations, function_tolerance, parameter_tolerance: per round; stop
        when the relative cost decrease of an accepted step falls below
        function_tolerance, or the step below parameter_tolerance. 200: near-
        collinear sequences crawl along narrow valleys (Corridor from the
        averaging's 25 px start needs about 150 iterations in all).
    refine_points_first: refine each point against the starting cameras
        before the first round (least squares, then Huber). On Corridor this
        took the result from 3.8 px (points triangulated near the epipole,
        8500 px off, dominating the start) to 0.23 px.
    graduated: the first round starts in least squares and shrinks the Huber
        threshold (3x the median residual, then /4 per level) down to
        huber_px. From a start tens of pixels off, a 1 px Huber loss behaves
        like L1 and stops in poor local minima: measured on the benchmark,
        622 tracks kept an error above 4 px against 69 with the schedule.
    """

    huber_px: float = 1.5
    min_track_length: int = 3
    rounds: int = 2
    outlier_px: float = 4.0
    max_iterations: int = 200
    function_tolerance: float = 1e-6
    parameter_tolerance: float = 1e-10
    initial_damping: float = 1e-4
    graduated: bool = True
    refine_points_first: bool = True


@dataclass
class ProjectiveBAResult:
    """Refined cameras and points, in the caller's frame and pixel units.

    P: (n, 3, 4), NaN rows for unregistered cameras, each scaled to the input's
       Frobenius norm and sign.
    X: refined points in the caller's form: (N, 3) inhomogeneous (NaN at
       infinity) if the input was (N, 3), else (N, 4) homogeneous.
    X_h: (N, 4) homogeneous points, unit norm.
    residuals: (n_obs, 2) pixel residual (projection - observation) of every
       observation of `tracks`; NaN where the camera is not registered.
    used: (n_obs,) observations in the last adjustment round.
    inliers: (n_obs,) registered observations whose final error <= outlier_px.
    mean_error_before / mean_error_after: mean pixel error over the
       observations of the first round, before and after.
    mean_error_inliers: mean pixel error over `inliers` after.
    iterations: LM iterations over all rounds.
    adjusted_tracks: (N,) tracks that took part in the last round; the others
       with two or more inlier views were re-triangulated.
    """

    P: np.ndarray
    X: np.ndarray
    X_h: np.ndarray
    residuals: np.ndarray
    used: np.ndarray
    inliers: np.ndarray
    mean_error_before: float
    mean_error_after: float
    mean_error_inliers: float
    iterations: int
    converged: bool
    adjusted_tracks: np.ndarray
    seconds: float
    rounds: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------------------
# generic Levenberg-Marquardt with a Schur complement on the camera block


@dataclass(frozen=True)
class LMSettings:
    huber: float = 1.0  # on the length of each 2-vector residual; inf = least squares
    huber_start: float | None = None  # graduated robustness: start here, shrink 4x per level
    level_tolerance: float = 1e-3  # relative decrease that ends a level of the schedule
    global_prior_sigma: tuple | None = None  # Gaussian prior on the global parameters...
    global_prior_offset: tuple | None = None  # ...whose mean is start - offset (default: the start)
    max_iterations: int = 100
    function_tolerance: float = 1e-6
    parameter_tolerance: float = 1e-10
    initial_damping: float = 1e-4
    min_diagonal: float = 1e-10  # relative floor of the Marquardt scaling


@dataclass
class LMReport:
    iterations: int
    converged: bool
    cost_initial: float
    cost_final: float
    reason: str
    costs: list[float]


def robust_cost(e: np.ndarray, huber: float) -> float:
    """0.5 * sum of Huber rho(|e_k|^2) over 2-vector residuals e (m, 2)."""
    s = np.einsum("ij,ij->i", e, e)
    if not np.isfinite(huber):
        return 0.5 * float(s.sum())
    d2 = huber * huber
    r = np.where(s <= d2, s, 2.0 * huber * np.sqrt(s) - d2)
    return 0.5 * float(r.sum())


def _next_level(delta: float, target: float, e: np.ndarray) -> float:
    """Graduated robustness: from least squares (inf) to 3x the median residual,
    then down by 4x per level to the target threshold."""
    if not np.isfinite(delta):
        return max(target, 3.0 * float(np.median(np.sqrt(np.einsum("ij,ij->i", e, e)))))
    return max(target, delta / 4.0)


def _huber_weights(e: np.ndarray, huber: float) -> np.ndarray:
    if not np.isfinite(huber):
        return np.ones(len(e))
    n = np.sqrt(np.einsum("ij,ij->i", e, e))
    return np.where(n <= huber, 1.0, huber / np.maximum(n, 1e-300))


# The reduced camera system couples every two views of a point: its blocks come from the list of those pairs of
# observations, which costs memory (about 80 bytes a pair while it is built, 1.3 GiB here) and time with the
# square of the tracks' lengths (an uncalibrated 1000-camera KITTI trajectory, tracks of 59 views, has 143
# million pairs). A joint solve keeps at most this many pairs: past it, each track keeps the views that fit,
# spread along it (`joint_observations`), and the points are then refined alone on all their views. The
# paper's track files have at most 0.5 million pairs (Sphinx), a 250-frame trajectory 7.0 million.
MAX_OBSERVATION_PAIRS = 2 ** 24


def joint_observations(cam: np.ndarray, pt: np.ndarray) -> np.ndarray | None:
    """Mask of the observations (of camera cam[k] and point pt[k]) that a joint solve keeps within
    MAX_OBSERVATION_PAIRS, spread along each track in camera order; None when it keeps them all."""
    cap = largest_view_cap(np.bincount(pt), lambda c: int((c * (c - 1) // 2).sum()) <= MAX_OBSERVATION_PAIRS)
    if cap is None:
        return None
    order = np.argsort(cam, kind="stable")
    keep = np.empty(len(pt), bool)
    keep[order] = spread_views(pt[order], cap)
    return keep


class _Structure:
    """Index structure of a bundle problem whose observations are sorted by camera:
    camera slices, sums per point, and the observation pairs that share a point,
    grouped by camera pair."""

    def __init__(self, cam: np.ndarray, pt: np.ndarray, n_cams: int, n_points: int):
        m = len(cam)
        self.cam, self.pt, self.n_cams, self.n_points = cam, pt, n_cams, n_points
        self.cam_start = np.searchsorted(cam, np.arange(n_cams + 1)).tolist()
        self.by_pt = csr_matrix((np.ones(m), (pt, np.arange(m))), shape=(n_points, m))
        # observation pairs (a, b) of one point with cam[a] < cam[b]
        order = np.lexsort((cam, pt))
        p_sorted = pt[order]
        counts = np.bincount(p_sorted, minlength=n_points)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        n_after = counts[p_sorted] - (np.arange(m) - starts[p_sorted]) - 1  # partners later in the same track
        a_pos = np.repeat(np.arange(m), n_after)
        b_pos = a_pos + 1 + (np.arange(len(a_pos)) - np.repeat(np.cumsum(n_after) - n_after, n_after))
        a, b = order[a_pos], order[b_pos]
        del a_pos, b_pos
        # within a point the observations are sorted by camera, so cam[a] < cam[b]
        key = cam[a].astype(np.int64) * n_cams + cam[b]
        srt = np.argsort(key, kind="stable")
        self.pair_a, self.pair_b = a[srt], b[srt]
        key = key[srt]
        uk, st = np.unique(key, return_index=True)
        self.pairs = list(zip((uk // n_cams).tolist(), (uk % n_cams).tolist(), st.tolist(),
                              np.append(st[1:], len(key)).tolist()))

    def per_camera(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """sum_k A_k^T B_k over each camera's observations, A (m, r, p), B (m, r[, q])."""
        out = []
        for i in range(self.n_cams):
            s, t = self.cam_start[i], self.cam_start[i + 1]
            a = A[s:t].reshape(-1, A.shape[-1])
            b = B[s:t].reshape((-1,) + ((B.shape[-1],) if B.ndim == 3 else ()))
            out.append(a.T @ b)
        return np.array(out).reshape((self.n_cams, A.shape[-1]) + ((B.shape[-1],) if B.ndim == 3 else ()))


def _block_sums(S: csr_matrix, blocks: np.ndarray) -> np.ndarray:
    """Sum per-observation blocks (m, ...) into per-point blocks."""
    shp = blocks.shape[1:]
    return np.asarray(S @ blocks.reshape(len(blocks), -1)).reshape((S.shape[0],) + shp)


def schur_levenberg_marquardt(linearise: Callable, evaluate: Callable, retract: Callable, state,
                              cam: np.ndarray, pt: np.ndarray, n_cams: int, n_points: int,
                              settings: LMSettings = LMSettings(), progress=None, cancel=None,
                              label: str = "bundle adjustment"):
    """Minimise 0.5 sum_k rho(|e_k|^2) over camera-side and point-side blocks.

    linearise(state) -> (e (m, 2), Jc (m, 2, pc), Jp (m, 2, pp)): residuals and
        the Jacobians with respect to the local (tangent) parameters of the
        camera cam[k] and the point pt[k] of observation k.
    evaluate(state) -> e (m, 2).
    retract(state, dc (n_cams, pc), dp (n_points, pp)) -> new state.
    Optionally linearise also returns Jg (m, 2, g), the Jacobian of a few
    global parameters that every observation shares (shared intrinsics);
    retract then takes dg (g,) as a fourth argument.
    Observations sorted by camera are fastest (they are re-ordered otherwise).
    With `huber_start`, the Huber threshold follows a graduated schedule from
    there down to `huber` (see `_next_level`).

    Returns (state, LMReport).
    """
    cam, pt = np.asarray(cam), np.asarray(pt)
    if len(cam) and np.any(np.diff(cam) < 0):
        perm = np.argsort(cam, kind="stable")
        lin0, ev0 = linearise, evaluate

        def linearise(s):
            return tuple(a[perm] for a in lin0(s))  # noqa: F811

        def evaluate(s):
            return ev0(s)[perm]

        cam, pt = cam[perm], pt[perm]
    st = _Structure(cam, pt, n_cams, n_points)
    target = settings.huber
    delta = target if settings.huber_start is None else max(target, settings.huber_start)
    lin = linearise(state)
    e, Jc, Jp = lin[:3]
    Jg = lin[3] if len(lin) > 3 else None
    # a Gaussian prior on the global parameters, centred at their start: the
    # engine tracks their total change dg_sum itself
    ip = None
    if Jg is not None and settings.global_prior_sigma is not None:
        ip = 1.0 / np.asarray(settings.global_prior_sigma, float) ** 2
    dg_sum = np.zeros(Jg.shape[2]) if Jg is not None else None
    if dg_sum is not None and settings.global_prior_offset is not None:
        dg_sum = np.asarray(settings.global_prior_offset, float).copy()

    def prior(d):
        return 0.0 if ip is None else 0.5 * float(np.sum(ip * d * d))

    F = robust_cost(e, delta) + (prior(dg_sum) if dg_sum is not None else 0.0)
    F0 = F if delta == target else robust_cost(e, target) + (prior(dg_sum) if dg_sum is not None else 0.0)
    lam, nu = settings.initial_damping, 2.0
    costs = [F]
    reason, converged, it = "max iterations", False, 0
    if not np.isfinite(F):
        raise ValueError(f"{label}: the initial residuals are not finite")
    for it in range(1, settings.max_iterations + 1):
        if cancel is not None and cancel():
            raise Cancelled(f"{label} cancelled")
        sw = np.sqrt(_huber_weights(e, delta))[:, None]
        Jcw = Jc * sw[:, :, None]
        Jpw = Jp * sw[:, :, None]
        ew = e * sw
        U = st.per_camera(Jcw, Jcw)
        gc = st.per_camera(Jcw, ew)
        V = _block_sums(st.by_pt, np.matmul(np.swapaxes(Jpw, 1, 2), Jpw))
        gp = _block_sums(st.by_pt, np.matmul(np.swapaxes(Jpw, 1, 2), ew[:, :, None])[:, :, 0])
        WoT = np.matmul(np.swapaxes(Jpw, 1, 2), Jcw)  # W_k^T, (m, pp, pc)
        glob = None
        if Jg is not None:
            Jgw = Jg * sw[:, :, None]
            g2 = Jgw.reshape(-1, Jg.shape[2])
            Ug = g2.T @ g2
            if ip is not None:
                Ug = Ug + np.diag(ip)
            glob = {"U": Ug, "Ucg": st.per_camera(Jcw, Jgw), "g": g2.T @ ew.ravel() + (0.0 if ip is None else ip * dg_sum),
                    "W": _block_sums(st.by_pt, np.matmul(np.swapaxes(Jpw, 1, 2), Jgw)),
                    "D": np.maximum(np.diag(Ug).copy(), 1e-300)}
        Dc = np.diagonal(U, axis1=1, axis2=2).copy()
        Dp = np.diagonal(V, axis1=1, axis2=2).copy()
        floor = settings.min_diagonal * max(float(Dc.max()) if Dc.size else 0.0, float(Dp.max()) if Dp.size else 0.0, 1e-300)
        Dc = np.maximum(Dc, floor)
        Dp = np.maximum(Dp, floor)
        accepted = False
        for _inner in range(30):
            step = _solve_damped(st, U, V, WoT, gc, gp, Dc, Dp, lam, glob)
            if step is None:  # not positive definite: more damping
                lam *= nu
                nu *= 2.0
                continue
            dc, dp, dg = step
            predicted = 0.5 * (lam * (np.sum(Dc * dc * dc) + np.sum(Dp * dp * dp))
                               - (np.sum(gc * dc) + np.sum(gp * dp)))
            if glob is not None:
                predicted += 0.5 * (lam * np.sum(glob["D"] * dg * dg) - np.sum(glob["g"] * dg))
                new_state = retract(state, dc, dp, dg)
            else:
                new_state = retract(state, dc, dp)
            e_new = evaluate(new_state)
            F_new = robust_cost(e_new, delta) + (prior(dg_sum + dg) if glob is not None else 0.0)
            rho = (F - F_new) / predicted if predicted > 0 else -1.0
            if np.isfinite(F_new) and rho > 0:
                accepted = True
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            lam *= nu
            nu *= 2.0
        if _log.isEnabledFor(logging.DEBUG):
            _log.debug("%s: it %d F %.6g -> %.6g rho %.3f lambda %.3g retries %d huber %.3g",
                       label, it, F, F_new, rho, lam, _inner, delta)
        if not accepted:
            if delta > target:  # minimum of this level: go on with the next one
                delta = _next_level(delta, target, e)
                F = robust_cost(e, delta) + (prior(dg_sum) if dg_sum is not None else 0.0)
                lam, nu = settings.initial_damping, 2.0
                continue
            reason, converged = "no decrease", True  # at a (numerical) minimum
            break
        step_norm = float(np.sqrt(np.sum(dc * dc) + np.sum(dp * dp) + (np.sum(dg * dg) if dg is not None else 0.0)))
        decrease = F - F_new
        state = new_state
        if dg is not None:
            dg_sum = dg_sum + dg
        lin = linearise(state)
        e, Jc, Jp = lin[:3]
        Jg = lin[3] if len(lin) > 3 else None
        F = robust_cost(e, delta) + prior(dg_sum) if dg_sum is not None else robust_cost(e, delta)
        costs.append(F)
        if progress is not None:
            progress(it / settings.max_iterations, f"{label}: iteration {it}, cost {F:.6g}")
        if delta > target:
            if decrease <= settings.level_tolerance * (F + decrease):
                delta = _next_level(delta, target, e)  # next level of the schedule
                F = robust_cost(e, delta) + (prior(dg_sum) if dg_sum is not None else 0.0)
                lam, nu = settings.initial_damping, 2.0
            continue
        if decrease <= settings.function_tolerance * max(F + decrease, 1e-300):
            reason, converged = "function tolerance", True
            break
        if step_norm <= settings.parameter_tolerance * np.sqrt(n_cams + n_points):
            reason, converged = "parameter tolerance", True
            break
    if delta > target:  # stopped early: report the cost at the target threshold
        F = robust_cost(e, target) + (prior(dg_sum) if dg_sum is not None else 0.0)
    return state, LMReport(it, converged, F0, F, reason, costs)


def _solve_damped(st: _Structure, U, V, WoT, gc, gp, Dc, Dp, lam, glob=None):
    """One damped Gauss-Newton step by the Schur complement on the cameras.

    With V_j = L_j L_j^T and Z_k^T = L_j^-1 W_k^T, the reduced system is
    S = U - sum_j Z_j Z_j^T, its right-hand side -gc + sum_k Z_k L_j^-1 gp_j,
    and the points follow by back-substitution. The off-diagonal blocks of S
    come from one BLAS product per pair of cameras that share points. Global
    parameters (glob) add a last block row and column to S.
    """
    pp = V.shape[1]
    try:
        L = np.linalg.cholesky(V + lam * Dp[:, :, None] * np.eye(pp))
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.inv(L)  # (N, pp, pp) lower triangular
    cam, pt = st.cam, st.pt
    n, pc = U.shape[0], U.shape[1]
    Ligp = np.matmul(Li, gp[:, :, None])[:, :, 0]
    if n == 0 and glob is None:
        return np.zeros((0, pc)), -np.matmul(np.swapaxes(Li, 1, 2), Ligp[:, :, None])[:, :, 0], None
    Zt = np.matmul(Li[pt], WoT)  # Z_k^T, (m, pp, pc)
    sparse = n * pc > DENSE_LIMIT
    S = _reduced_camera_system(st, Zt, U + lam * Dc[:, :, None] * np.eye(pc), dense=not sparse)
    b = (-gc + st.per_camera(Zt, Ligp[pt])).ravel()
    coupling = None
    if glob is not None:  # the global parameters' rows of the reduced system
        ng = len(glob["g"])
        Zg = np.matmul(Li, glob["W"])  # L^-1 W_g^T per point, (N, pp, g)
        z2 = Zg.reshape(-1, ng)
        coupling = ((glob["Ucg"] - st.per_camera(Zt, Zg[pt])).reshape(n * pc, ng),
                    glob["U"] + lam * np.diag(glob["D"]) - z2.T @ z2, -glob["g"] + z2.T @ Ligp.ravel())
    solve = _solve_sparse if sparse else _solve_dense
    x = solve(S, b, coupling)
    if x is None or not np.all(np.isfinite(x)):
        return None
    dc = x[:n * pc].reshape(n, pc)
    t = -gp - _block_sums(st.by_pt, np.matmul(WoT, dc[cam][:, :, None])[:, :, 0])
    dg = None
    if glob is not None:
        dg = x[n * pc:]
        t -= np.matmul(glob["W"], dg)
    dp = np.matmul(np.swapaxes(Li, 1, 2), np.matmul(Li, t[:, :, None]))[:, :, 0]
    return dc, dp, dg


DENSE_LIMIT = 6000  # reduced systems larger than this are solved sparse (about 550 projective cameras)


def _reduced_camera_system(st: _Structure, Zt: np.ndarray, diag: np.ndarray, dense: bool):
    """S = blockdiag(diag) - sum over points of Z_k Z_l^T for the pairs (k, l) of its observations:
    one BLAS product per pair of cameras that share points gives each off-diagonal block."""
    m, pp, pc = Zt.shape
    n = len(diag)
    diag = diag - st.per_camera(Zt, Zt)
    Z2 = Zt.reshape(m, pp * pc)
    pa, pb = st.pair_a, st.pair_b
    blocks = [Z2.take(pa[s:t], axis=0).reshape(-1, pc).T @ Z2.take(pb[s:t], axis=0).reshape(-1, pc)
              for _i, _j, s, t in st.pairs]
    if dense:
        S = np.zeros((n * pc, n * pc))
        for i in range(n):
            S[i * pc:(i + 1) * pc, i * pc:(i + 1) * pc] = diag[i]
        for (i, j, _s, _t), B in zip(st.pairs, blocks):
            S[i * pc:(i + 1) * pc, j * pc:(j + 1) * pc] = -B
            S[j * pc:(j + 1) * pc, i * pc:(i + 1) * pc] = -B.T
        return S
    # block-sparse rows: each camera's diagonal block, the blocks (i, j) and their transposes (j, i)
    B = np.array(blocks).reshape(-1, pc, pc)
    i, j = np.array([p[:2] for p in st.pairs], np.int64).reshape(-1, 2).T
    rows, cols = np.r_[np.arange(n), i, j], np.r_[np.arange(n), j, i]
    order = np.lexsort((cols, rows))
    data = np.concatenate([diag, -B, -np.swapaxes(B, 1, 2)])[order]
    return bsr_matrix((data, cols[order], np.searchsorted(rows[order], np.arange(n + 1))), shape=(n * pc, n * pc))


def _solve_dense(S, b, coupling):
    """The reduced camera system (and the global parameters' rows) as one dense matrix, by Cholesky."""
    if coupling is not None:
        Scg, Sgg, bg = coupling
        S = np.block([[S, Scg], [Scg.T, Sgg]])
        b = np.concatenate([b, bg])
    try:
        c = scipy.linalg.cho_factor(S, lower=True, check_finite=False)
        return scipy.linalg.cho_solve(c, b, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return None


def _solve_sparse(S, b, coupling):
    """The reduced camera system as a sparse matrix (only camera pairs that share
    points have a block), factorised by SuperLU. For large scenes, where the
    dense 11n x 11n system would not fit or take too long.

    The few global parameters (a shared focal length) couple every camera, so
    they are not put into the sparse matrix: they are eliminated last, by the
    Schur complement of the camera block, Sgg - Scg^T S^-1 Scg (one solve per
    global parameter with the same factorisation).
    """
    from scipy.sparse.linalg import splu

    S = S.tocsr().T  # symmetric: its CSR arrays read as CSC, without a transpose
    try:  # S is symmetric positive definite: a symmetric fill-reducing order, no pivoting (5x faster than
        # SuperLU's default on a 1000-camera trajectory's system: 4.6 against 23.4 s)
        lu = splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:  # SuperLU: a singular reduced system
        return None
    if coupling is None:
        return lu.solve(b)
    Scg, Sgg, bg = coupling
    Y = lu.solve(np.asfortranarray(np.c_[b, Scg]))
    try:
        xg = np.linalg.solve(Sgg - Scg.T @ Y[:, 1:], bg - Scg.T @ Y[:, 0])
    except np.linalg.LinAlgError:
        return None
    return np.concatenate([Y[:, 0] - Y[:, 1:] @ xg, xg])


# ---------------------------------------------------------------------------
# sphere tangent spaces (Householder)


def householder_to_last(v: np.ndarray) -> np.ndarray:
    """u (..., d) with H = I - 2 u u^T / |u|^2 mapping unit v to -sign(v_d) e_d.

    The first d-1 columns of H are then an orthonormal basis of the tangent
    space of the sphere at v; |u|^2 = 2 + 2|v_d| >= 2, so it is always stable.
    """
    u = v.copy()
    s = np.where(v[..., -1] >= 0, 1.0, -1.0)
    u[..., -1] += s
    return u


def tangent_jacobian(J: np.ndarray, u: np.ndarray) -> np.ndarray:
    """J (..., r, d) times the tangent basis H[:, :d-1] of u (..., d)."""
    uu = np.einsum("...i,...i->...", u, u)
    Ju = np.einsum("...ri,...i->...r", J, u)
    JH = J - (2.0 / uu)[..., None, None] * Ju[..., :, None] * u[..., None, :]
    return JH[..., :-1]


def tangent_step(u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """H[:, :d-1] @ d for each row (d has one entry fewer than u)."""
    full = np.concatenate([d, np.zeros(d.shape[:-1] + (1,))], axis=-1)
    uu = np.einsum("...i,...i->...", u, u)
    return full - (2.0 * np.einsum("...i,...i->...", u, full) / uu)[..., None] * u


def _unit(a: np.ndarray, axes) -> np.ndarray:
    n = np.sqrt(np.sum(a * a, axis=axes, keepdims=True))
    return a / np.maximum(n, 1e-300)


# ---------------------------------------------------------------------------
# normalisation


def image_normalisation(xy: np.ndarray, image: np.ndarray, n: int) -> np.ndarray:
    """Hartley's isotropic normalisation per image (n, 3, 3): centroid 0, mean distance sqrt 2.

    Images without observations get the identity.
    """
    cnt = np.bincount(image, minlength=n).astype(float)
    c = np.stack([np.bincount(image, weights=xy[:, k], minlength=n) for k in range(2)], axis=1)
    c = c / np.maximum(cnt, 1)[:, None]
    d = np.linalg.norm(xy - c[image], axis=1)
    md = np.bincount(image, weights=d, minlength=n) / np.maximum(cnt, 1)
    s = np.where((cnt > 0) & (md > 1e-12), np.sqrt(2.0) / np.maximum(md, 1e-300), 1.0)
    c[cnt == 0] = 0.0
    T = np.zeros((n, 3, 3))
    T[:, 0, 0] = s
    T[:, 1, 1] = s
    T[:, 0, 2] = -s * c[:, 0]
    T[:, 1, 2] = -s * c[:, 1]
    T[:, 2, 2] = 1.0
    return T


def world_normalisation(Xh: np.ndarray) -> np.ndarray:
    """A similarity D (4x4) that centres the finite points at their median and
    scales their median distance to 1. Robust to far points; D = I if fewer
    than 4 points are finite."""
    w = Xh[:, 3]
    nrm = np.linalg.norm(Xh, axis=1)
    fin = np.abs(w) > 1e-8 * np.maximum(nrm, 1e-300)
    if np.count_nonzero(fin) < 4:
        return np.eye(4)
    Xe = Xh[fin, :3] / w[fin, None]
    c = np.median(Xe, axis=0)
    s = float(np.median(np.linalg.norm(Xe - c, axis=1)))
    if not np.isfinite(s) or s <= 0:
        return np.eye(4)
    D = np.eye(4)
    D[:3, :3] /= s
    D[:3, 3] = -c / s
    return D


def as_homogeneous(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] not in (3, 4):
        raise InputError(f"points must be (N, 3) or (N, 4), got shape {X.shape}")
    return X.copy() if X.shape[1] == 4 else np.concatenate([X, np.ones((len(X), 1))], axis=1)


# ---------------------------------------------------------------------------
# the projective model


class _ProjectiveModel:
    """Residuals and Jacobians in normalised coordinates, scaled to pixels.

    State: (Pn (c, 3, 4) unit Frobenius, Xn (p, 4) unit). Observation k sees
    point pt[k] in camera cam[k] at normalised position xn[k]; k_px[k] turns
    a normalised residual into pixels (1 / Hartley scale).
    """

    def __init__(self, cam, pt, xn, k_px):
        self.cam, self.pt, self.xn, self.k = cam, pt, xn, k_px

    def _project(self, Pn, Xn):
        x = np.einsum("kij,kj->ki", Pn[self.cam], Xn[self.pt])
        z = x[:, 2]
        z = np.where(np.abs(z) < 1e-300, 1e-300, z)
        return x, z

    def evaluate(self, state):
        Pn, Xn = state
        x, z = self._project(Pn, Xn)
        return (x[:, :2] / z[:, None] - self.xn) * self.k[:, None]

    def _linearise_projection(self, state):
        """Residuals e, d(pixels)/d(projected x) A (m, 2, 3), and each observation's camera and point."""
        Pn, Xn = state
        x, z = self._project(Pn, Xn)
        uv = x[:, :2] / z[:, None]
        e = (uv - self.xn) * self.k[:, None]
        A = np.zeros((len(self.cam), 2, 3))
        f = self.k / z
        A[:, 0, 0] = f
        A[:, 1, 1] = f
        A[:, :, 2] = -uv * f[:, None]
        return e, A, Pn[self.cam], Xn[self.pt]

    def linearise(self, state):
        e, A, Pk, Xk = self._linearise_projection(state)
        # d(pi)/d vec(P) (row-major) = A kron X^T
        Gc = (A[:, :, :, None] * Xk[:, None, None, :]).reshape(len(A), 2, 12)
        Jc = tangent_jacobian(Gc, self.uP[self.cam])
        return e, Jc, self._point_jacobian(A, Pk)

    def linearise_points(self, state):
        """Residuals and point Jacobians only, for adjusting the points against fixed cameras."""
        e, A, Pk, _ = self._linearise_projection(state)
        return e, self._point_jacobian(A, Pk)

    def _point_jacobian(self, A, Pk):
        return tangent_jacobian(A @ Pk, self.uX[self.pt])

    def retract(self, state, dc, dp):
        Pn, Xn = state
        c = Pn.shape[0]
        Pv = Pn.reshape(c, 12) + tangent_step(self.uP, dc)
        Xv = Xn + tangent_step(self.uX, dp)
        return _unit(Pv, 1).reshape(c, 3, 4), _unit(Xv, 1)

    def set_bases(self, state):
        Pn, Xn = state
        self.uP = householder_to_last(Pn.reshape(len(Pn), 12))
        self.uX = householder_to_last(Xn)


def _run_projective_lm(Pn, Xn, cam, pt, xn, k_px, settings, progress, cancel, label):
    """LM where the tangent bases follow the current estimate.

    The Householder bases are re-anchored at every accepted step (inside
    linearise) so the parameterisation never degenerates.
    """
    model = _ProjectiveModel(cam, pt, xn, k_px)

    def linearise(state):
        model.set_bases(state)
        return model.linearise(state)

    state, rep = schur_levenberg_marquardt(linearise, model.evaluate, model.retract, (Pn, Xn), cam, pt,
                                           len(Pn), len(Xn), settings, progress, cancel, label)
    return state, rep


def refine_points(Pn: np.ndarray, Xn: np.ndarray, cam: np.ndarray, pt: np.ndarray, xn: np.ndarray,
                  k_px: np.ndarray, huber: float, iterations: int = 15) -> np.ndarray:
    """Refine points against fixed cameras (each point alone, batched).

    Per-point Gauss-Newton with a per-point damping and acceptance test, so
    that one bad point never holds the others back.
    """
    model = _ProjectiveModel(cam, pt, xn, k_px)
    n_p = len(Xn)
    by_pt = csr_matrix((np.ones(len(pt)), (pt, np.arange(len(pt)))), shape=(n_p, len(pt)))
    lam = np.full(n_p, 1e-3)

    def per_point_cost(e):
        s = np.einsum("ij,ij->i", e, e)
        d2 = huber * huber
        r = np.where(s <= d2, s, 2.0 * huber * np.sqrt(s) - d2) if np.isfinite(huber) else s
        return np.asarray(by_pt @ r).ravel()

    state = (Pn, Xn)
    for _ in range(iterations):
        model.uX = householder_to_last(state[1])
        e, Jp = model.linearise_points(state)
        cost = per_point_cost(e)
        w = _huber_weights(e, huber)
        Jpw = Jp * w[:, None, None]
        V = _block_sums(by_pt, np.matmul(np.swapaxes(Jpw, 1, 2), Jp))
        g = _block_sums(by_pt, np.einsum("kri,kr->ki", Jpw, e))
        D = np.maximum(np.diagonal(V, axis1=1, axis2=2), 1e-12 * max(float(V.max()), 1e-300))
        A = V + lam[:, None, None] * D[:, :, None] * np.eye(3)
        dp = -np.linalg.solve(A, g[:, :, None])[:, :, 0]
        moved = _unit(state[1] + tangent_step(model.uX, dp), 1)
        new_cost = per_point_cost(model.evaluate((Pn, moved)))
        ok = np.isfinite(new_cost) & (new_cost < cost)
        X_new = np.where(ok[:, None], moved, state[1])
        lam = np.where(ok, lam / 3.0, lam * 4.0)
        state = (Pn, X_new)
        if np.all(np.abs(cost - np.where(ok, new_cost, cost)) <= 1e-10 * np.maximum(cost, 1e-300)):
            break
    return state[1]


# ---------------------------------------------------------------------------
# the stage


def _dlt(Pn: np.ndarray, cam: np.ndarray, pt: np.ndarray, xn: np.ndarray, n_points: int) -> np.ndarray:
    """Linear triangulation (unit homogeneous points) in normalised coordinates."""
    Po = Pn[cam]
    r1 = xn[:, 0:1] * Po[:, 2] - Po[:, 0]
    r2 = xn[:, 1:2] * Po[:, 2] - Po[:, 1]
    r1 = _unit(r1, 1)
    r2 = _unit(r2, 1)
    outer = (r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :]).reshape(-1, 16)
    by_pt = csr_matrix((np.ones(len(pt)), (pt, np.arange(len(pt)))), shape=(n_points, len(pt)))
    A = np.asarray(by_pt @ outer).reshape(-1, 4, 4)
    _, v = np.linalg.eigh(A)
    return v[:, :, 0]


def projective_bundle_adjust(P: np.ndarray, X: np.ndarray, tracks: Tracks,
                             options: ProjectiveBAOptions = ProjectiveBAOptions(),
                             progress=None, cancel=None) -> ProjectiveBAResult:
    """Refine projective cameras P (n, 3, 4, pixels, NaN = unregistered) and points
    X ((N, 3) or (N, 4), indexed by tracks.track) by robust bundle adjustment.

    Round r optimises every track with at least `min_track_length` inlier
    observations in registered images; between rounds, observations with an
    error above `outlier_px` are dropped. Tracks left out (short, or emptied
    by outliers) but still seen in two registered images are re-triangulated
    against the refined cameras. Raises `Cancelled` when cancel() turns true.
    """
    t0 = time.perf_counter()
    P = np.asarray(P, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise InputError(f"cameras must be (n, 3, 4), got shape {P.shape}")
    Xh_in = as_homogeneous(X)
    n, N = len(P), tracks.n_tracks
    if len(Xh_in) != N:
        raise InputError(f"{len(Xh_in)} points for {N} tracks")
    registered = np.all(np.isfinite(P), axis=(1, 2)) & (np.linalg.norm(np.nan_to_num(P), axis=(1, 2)) > 0)
    if np.count_nonzero(registered) < 2:
        raise InputError("projective bundle adjustment needs at least two registered cameras")
    if np.any(tracks.image >= n) or np.any(tracks.image < 0):
        raise InputError("tracks refer to images outside the camera array")
    n_obs = len(tracks.track)
    obs_reg = registered[tracks.image]
    point_ok = np.all(np.isfinite(Xh_in), axis=1) & (np.linalg.norm(np.nan_to_num(Xh_in), axis=1) > 0)

    # normalisation of images and world
    T = image_normalisation(tracks.xy[obs_reg], tracks.image[obs_reg], n)
    k_px_img = 1.0 / T[:, 0, 0]
    D = world_normalisation(Xh_in[point_ok])
    Dinv = np.linalg.inv(D)
    Pn_all = np.zeros((n, 3, 4))
    Pn_all[registered] = _unit(T[registered] @ P[registered] @ Dinv, (1, 2))
    Xn = np.zeros((N, 4))
    Xn[point_ok] = _unit(Xh_in[point_ok] @ D.T, 1)
    xn_all = tracks.xy * T[tracks.image, 0, 0][:, None] + T[tracks.image, :2, 2]
    reg_idx = np.flatnonzero(registered)
    cam_of = -np.ones(n, dtype=int)
    cam_of[reg_idx] = np.arange(len(reg_idx))
    Pn = Pn_all[reg_idx]

    settings = LMSettings(huber=options.huber_px, max_iterations=options.max_iterations,
                          function_tolerance=options.function_tolerance,
                          parameter_tolerance=options.parameter_tolerance,
                          initial_damping=options.initial_damping)
    active = obs_reg & point_ok[tracks.track]
    rounds: list[dict] = []
    total_it, converged = 0, True
    before = after = float("nan")
    adjusted = np.zeros(N, bool)
    used = np.zeros(n_obs, bool)
    for r in range(max(1, options.rounds)):
        length = np.bincount(tracks.track[active], minlength=N)
        adjusted = length >= options.min_track_length
        used = active & adjusted[tracks.track]
        if np.count_nonzero(used) == 0:
            raise InputError("no track is seen in enough registered images for bundle adjustment")
        pts = np.flatnonzero(adjusted)
        pt_of = -np.ones(N, dtype=int)
        pt_of[pts] = np.arange(len(pts))
        o = np.flatnonzero(used)
        o = o[np.argsort(tracks.image[o], kind="stable")]  # camera slices for the solver
        cam, pt = cam_of[tracks.image[o]], pt_of[tracks.track[o]]
        xn, k_px = xn_all[o], k_px_img[tracks.image[o]]
        model = _ProjectiveModel(cam, pt, xn, k_px)
        e0 = model.evaluate((Pn, Xn[pts]))
        if r == 0:
            before = float(np.mean(np.linalg.norm(e0, axis=1)))
            first_round_obs = o
            if options.refine_points_first:
                # points first, against the starting cameras (each point alone,
                # least squares then Huber): a start whose points were
                # triangulated badly, near an epipole or the plane at infinity,
                # otherwise costs the joint problem most of its iterations
                Xs = refine_points(Pn, Xn[pts], cam, pt, xn, k_px, np.inf, iterations=10)
                Xn[pts] = refine_points(Pn, Xs, cam, pt, xn, k_px, 3.0 * options.huber_px, iterations=10)

        def prog(f, msg, r=r):
            if progress is not None:
                progress((r + f) / max(1, options.rounds), f"round {r + 1}: {msg}")

        rs = settings
        if r == 0 and options.graduated:
            # graduated robustness: from far away a small Huber threshold turns the
            # problem L1-like, with bad local minima (measured: 7x more observations
            # stuck above 4 px); start wide and shrink towards huber_px
            rs = replace(settings, huber_start=np.inf)
        joint = joint_observations(cam, pt)
        j = slice(None) if joint is None else joint
        (Pn, Xa), rep = _run_projective_lm(Pn, Xn[pts], cam[j], pt[j], xn[j], k_px[j], rs, prog, cancel,
                                           "projective bundle adjustment")
        if joint is not None:  # the points on all their views, the cameras held
            Xa = refine_points(Pn, Xa, cam, pt, xn, k_px, options.huber_px)
        Xn[pts] = Xa
        total_it += rep.iterations
        converged = rep.converged
        e = model.evaluate((Pn, Xa))
        err = np.linalg.norm(e, axis=1)
        rounds.append({"observations": int(len(o)), "points": int(len(pts)), "iterations": rep.iterations,
                       "joint_observations": int(len(o) if joint is None else np.count_nonzero(joint)),
                       "reason": rep.reason, "mean_error_px": float(err.mean()),
                       "cost_initial": rep.cost_initial, "cost_final": rep.cost_final})
        outlier = np.zeros(n_obs, bool)
        outlier[o] = err > options.outlier_px
        if r + 1 < options.rounds:
            if not np.any(outlier):
                break
            active &= ~outlier

    # re-triangulate the tracks left out of the last round (short, or emptied by
    # outliers) from all their registered views, robustly
    Pn_all[reg_idx] = Pn
    res_all = np.full((n_obs, 2), np.nan)
    redo = (~adjusted) & (np.bincount(tracks.track[obs_reg], minlength=N) >= 2)
    if np.any(redo):
        pts = np.flatnonzero(redo)
        pt_of = -np.ones(N, dtype=int)
        pt_of[pts] = np.arange(len(pts))
        o = np.flatnonzero(obs_reg & redo[tracks.track])
        cam, pt = tracks.image[o], pt_of[tracks.track[o]]
        X0 = _dlt(Pn_all, cam, pt, xn_all[o], len(pts))
        Xn[pts] = refine_points(Pn_all, X0, cam, pt, xn_all[o], k_px_img[cam], options.huber_px)
        point_ok = point_ok | redo

    # final residuals and statistics
    oa = np.flatnonzero(obs_reg & point_ok[tracks.track])
    res_all[oa] = _project_pixels(Pn_all, Xn, tracks.image[oa], tracks.track[oa], xn_all[oa]) * k_px_img[tracks.image[oa], None]
    err = np.linalg.norm(res_all, axis=1)
    inliers = np.isfinite(err) & (err <= options.outlier_px)
    after = float(np.mean(err[first_round_obs]))
    inl_mean = float(np.mean(err[inliers])) if np.any(inliers) else float("nan")

    # back to the caller's frame
    P_out = np.full((n, 3, 4), np.nan)
    Pb = np.linalg.inv(T[reg_idx]) @ Pn @ D
    ref = P[reg_idx]
    scale = np.linalg.norm(ref, axis=(1, 2)) / np.maximum(np.linalg.norm(Pb, axis=(1, 2)), 1e-300)
    sign = np.sign(np.sum(Pb * ref, axis=(1, 2)))
    sign[sign == 0] = 1.0
    P_out[reg_idx] = Pb * (scale * sign)[:, None, None]
    Xh = Xn @ Dinv.T
    Xh = _unit(Xh, 1)
    # keep the caller's sign of each point where it had one
    s = np.sign(np.sum(Xh * Xh_in, axis=1))
    s[(s == 0) | ~np.isfinite(s)] = 1.0
    Xh *= s[:, None]
    valid = np.linalg.norm(Xh, axis=1) > 0
    Xh[~valid] = np.nan
    if np.asarray(X).shape[1] == 3:
        w = Xh[:, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            X_out = Xh[:, :3] / w
        X_out[~(np.abs(w[:, 0]) > 1e-12)] = np.nan
    else:
        X_out = Xh.copy()
    return ProjectiveBAResult(P=P_out, X=X_out, X_h=Xh, residuals=res_all, used=used, inliers=inliers,
                              mean_error_before=before, mean_error_after=after, mean_error_inliers=inl_mean,
                              iterations=total_it, converged=converged, adjusted_tracks=adjusted,
                              seconds=time.perf_counter() - t0, rounds=rounds)


def _project_pixels(Pn_all, Xn, image, track, xn):
    """Normalised residuals (projection - observation) for the given observations."""
    x = np.einsum("kij,kj->ki", Pn_all[image], Xn[track])
    z = x[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / z - xn
