"""Metric upgrade of a projective reconstruction by self-calibration.

A projective reconstruction (P_i, X_j) is metric up to a 4x4 transform H:
P_i H ~ K_i R_i [I | -C_i], with the points H^-1 X_j. We find H from the
constraints that real cameras satisfy: zero skew, square pixels, principal
point near the image centre and, by default, one focal length for all images
of the same size.

Steps, and why:

1. Normalise each camera by its image size (principal point prior at 0,
   focal ~ 1), and choose a projective frame in which a reference camera is
   [I | 0], balanced so that the other cameras' last columns have the size
   of their left 3x3 blocks. Then any metric upgrade is
   H = [[K_r, 0], [-p^T K_r, 1]] with the plane at infinity (p, 1) and the
   reference intrinsics K_r: 3 + (1 focal) unknowns once the constraints fix
   the rest (Hartley & Zisserman, 19.3).
2. Linear start: the absolute dual quadric Q* (10 unknowns) from linear
   equations on w*_i = P_i Q* P_i^T (w12 = w13 = w23 = 0, w11 = w22, and a
   weak focal prior w11 = w22 = f0^2 w33), with Pollefeys' reweighting by
   w33, then rank 3 and positive semidefiniteness enforced. One start per
   focal guess f0 (0.4 .. 10 x max(w, h)), since the cost has local minima.
3. Nonlinear refinement of (p, f) per start, minimising the deviation of each
   camera's intrinsics K_i = RQ(P_i H) from the constraints (skew / f, log
   aspect ratio, principal point offset in image units, log f_i / f), which
   are interpretable and scale-free. The best start wins, preferring starts
   whose plane at infinity leaves all cameras and points on one side
   (cheirality: a wrong plane at infinity through the scene can fit the
   constraints but splits the points).
4. Cheirality resolves the remaining point reflection (H -> H diag(1,1,1,-1)),
   so the points are in front of the cameras.
5. Euclidean refinement (when tracks are given): poses, points, the shared
   focal length and the principal point (under a prior around the image
   centre) are adjusted on the reprojection error, with
   K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]: the maximum-likelihood focal
   length, which the constraints only approximate (measured on noisy random
   layouts: median focal error 0.49% -> 0.16%).
6. Near-critical motion. Forward motion with little rotation (a car on a
   straight road) leaves the focal length almost unobservable from the
   constraints alone: pure translation fits every focal exactly. When the
   cameras rotate less than `critical_rotation_deg`, the refinement starts
   from a grid search instead: for each f of a log grid, the upgrade with f
   fixed is refined by the Euclidean adjustment at that f on a subset of the
   tracks, and the best grid point starts the joint adjustment (the minimum
   of the profile of f). The profile's curvature also gives an error bar,
   info["focal_std_rel"]. The small rotation and the principal point prior
   are what pin the focal length; how well depends on the rotation, which
   the tests and tests/refine/bench_selfcalib.py measure.

The Euclidean adjustment reuses the Levenberg-Marquardt / Schur solver of
`core.refine.projective` with a 6-parameter pose per camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..errors import Cancelled, InputError, ReconstructionError
from ..geometry import project_to_so3, rotation_angle_deg, skew
from ..tracks import Tracks
from .projective import (LMSettings, _dlt, as_homogeneous, householder_to_last, joint_observations, refine_points,
                         robust_cost, schur_levenberg_marquardt, tangent_jacobian, tangent_step)


@dataclass(frozen=True)
class SelfCalibOptions:
    """Settings of the metric upgrade.

    shared_focal: one focal length for all images; None (default) shares it
        when all registered images have the same size, which in practice means
        one camera (a video, a sequence, a track file). Sharing removes n-1
        unknowns and is what makes near-critical sequences solvable at all;
        photo collections of mixed zoom should pass False.
    focal_guesses: starting focal lengths, in units of max(width, height):
        from wide angle (0.4) to telephoto (10; the Oxford dinosaur turntable
        needs 4.5: its 656 px wide images have a ~2900 px focal length, and
        every start below 3 ended at f -> 0).
    weight_*: weights of the constraint residuals (skew / f, log aspect,
        principal point offset / max(w, h), log f_i / f). Skew, aspect and a
        shared focal are physical equalities (weight 1); the principal point
        is a prior (true offsets are a few percent of the image).
    focal_search: with tracks, the upgrade ends with a Euclidean adjustment of
        poses, points, the shared focal length and the principal point (under
        its prior), which is the reprojection-error estimate of f. "auto"
        starts it from the algebraic upgrade, or from a grid search over f
        when the motion is near-critical; "always" always runs the grid;
        "never" returns the algebraic upgrade. An algebraic focal length
        outside focal_range also sends "auto" to the grid.
    critical_rotation_deg: below this largest rotation between the reference
        camera and any other, the motion counts as near-critical.
    focal_range, focal_grid: the focal search grid (log-spaced), in units of
        max(width, height).
    huber_px: Huber threshold of the Euclidean adjustments.
    ba_iterations: iteration cap of each grid adjustment.
    search_tracks: tracks (a fixed random subset) used on the grid; the final
        joint adjustment uses all of them.
    focal_prior_sigma: relative std of a weak prior on f at the algebraic
        estimate in the final adjustment; None (default): no prior. Measured
        (0.3) on KITTI 0.5 px: frames 0-45 step 5 got worse (one of 5 seeds
        past 5%, pulled towards a -30% algebraic estimate) and frames 0-9,
        where the images do not fix f, stayed far off (median 46% instead of
        101%, the algebraic estimate itself being 17% off): not worth it.
    """

    shared_focal: bool | None = None
    focal_guesses: tuple[float, ...] = (0.4, 0.6, 0.9, 1.3, 2.0, 3.0, 4.5, 7.0, 10.0)
    weight_skew: float = 1.0
    weight_aspect: float = 1.0
    weight_principal_point: float = 0.3
    weight_focal: float = 1.0
    focal_search: str = "auto"
    critical_rotation_deg: float = 15.0
    focal_range: tuple[float, float] = (0.25, 10.0)
    focal_grid: int = 13
    huber_px: float = 1.5
    ba_iterations: int = 50
    principal_point_sigma: float | None = 0.02
    search_tracks: int = 600
    focal_prior_sigma: float | None = None


@dataclass
class MetricUpgrade:
    """A Euclidean reconstruction (up to a similarity) of a projective one.

    H: (4, 4) with P_i H ~ K_i R_i [I | -C_i] and points ~ H^-1 X. Exact (up to
       rounding) for the algebraic upgrade; when the Euclidean focal search ran
       (info["refined"]), K, R, C and points come from that adjustment and H
       is their least-squares fit (info["H_fit"] gives its relative error).
    K: (n, 3, 3) pixel intrinsics (NaN for unregistered cameras). From the
       algebraic upgrade they carry the small skew and offsets that the data
       imply; after the focal search they have zero skew, square pixels and
       the shared focal length and principal point of the adjustment.
    R: (n, 3, 3) camera from world; C: (n, 3) centres; points: (N, 3), NaN at
       infinity or when X was not given.
    focal: (n,) the focal length in pixels (the constrained estimate).
    K_pinhole: (n, 3, 3) the constrained intrinsics for a pinhole model (COLMAP
       PINHOLE / SIMPLE_PINHOLE): zero skew, square pixels, `focal`, and the
       principal point of the focal search or else the image centre. Use
       these, with R and C, to start a Euclidean bundle adjustment.
    The frame: the reference camera at the origin with R = I, and unit median
    distance from it to the other cameras.
    """

    H: np.ndarray
    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    points: np.ndarray
    focal: np.ndarray
    registered: np.ndarray
    K_pinhole: np.ndarray | None = None
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------
# helpers


def _size_normalisation(sizes: np.ndarray) -> np.ndarray:
    """N_i mapping pixels to image-normalised coordinates: centre 0, max(w, h) -> 1."""
    s = sizes.max(axis=1)
    N = np.zeros((len(sizes), 3, 3))
    N[:, 0, 0] = N[:, 1, 1] = 1.0 / s
    N[:, 0, 2] = -0.5 * sizes[:, 0] / s
    N[:, 1, 2] = -0.5 * sizes[:, 1] / s
    N[:, 2, 2] = 1.0
    return N


def intrinsics_from_omega(w: np.ndarray):
    """Upper-triangular K (K33 = 1) with K K^T ~ w, batched, in closed form.

    Returns (fx, fy, skew, u, v, valid): valid is False where w is not
    positive definite (the plane at infinity passes through that camera).
    """
    w33 = w[..., 2, 2]
    ok = w33 > 1e-300
    w33 = np.where(ok, w33, 1.0)
    u = w[..., 0, 2] / w33
    v = w[..., 1, 2] / w33
    fy2 = w[..., 1, 1] / w33 - v * v
    ok &= fy2 > 0
    fy = np.sqrt(np.maximum(fy2, 1e-300))
    s = (w[..., 0, 1] / w33 - u * v) / fy
    fx2 = w[..., 0, 0] / w33 - u * u - s * s
    ok &= fx2 > 0
    fx = np.sqrt(np.maximum(fx2, 1e-300))
    return fx, fy, s, u, v, ok


def decompose(Pm: np.ndarray):
    """K, R, C of metric cameras Pm (n, 3, 4) ~ K R [I | -C], with det R = +1.

    K comes in closed form from w = M M^T (M the left 3x3), so P ~ K R [I | -C]
    holds to rounding; R is the exact rotation K^-1 M / cbrt(det).
    """
    M = Pm[:, :, :3]
    fx, fy, s, u, v, ok = intrinsics_from_omega(M @ np.swapaxes(M, 1, 2))
    K = np.zeros((len(Pm), 3, 3))
    K[:, 0, 0], K[:, 0, 1], K[:, 0, 2] = fx, s, u
    K[:, 1, 1], K[:, 1, 2] = fy, v
    K[:, 2, 2] = 1.0
    A = np.linalg.solve(K, M)
    d = np.cbrt(np.linalg.det(A))
    # a plane at infinity through a camera's centre leaves no finite K (a start the caller drops)
    finite = np.all(np.isfinite(A), axis=(1, 2)) & (np.abs(d) > 0)
    R = np.full_like(A, np.nan)
    R[finite] = project_to_so3(A[finite] / d[finite, None, None])  # removes rounding only: A / d is orthogonal
    C = np.full((len(Pm), 3), np.nan)
    C[finite] = -np.linalg.solve(M[finite], Pm[finite, :, 3:])[:, :, 0]
    return K, R, C, ok & finite


def _null4(P: np.ndarray) -> np.ndarray:
    return np.linalg.svd(P)[2][-1]


def _omega_coefficients(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Coefficients c (..., 10) with a^T Q b = c . q for symmetric Q packed as q."""
    iu = np.triu_indices(4)
    o = a[..., :, None] * b[..., None, :]
    o = o + np.swapaxes(o, -1, -2)
    o[..., np.arange(4), np.arange(4)] *= 0.5
    return o[..., iu[0], iu[1]]


def _unpack_q(q: np.ndarray) -> np.ndarray:
    iu = np.triu_indices(4)
    Q = np.zeros((4, 4))
    Q[iu] = q
    return Q + np.triu(Q, 1).T


# ---------------------------------------------------------------------------
# the algebraic upgrade in the normalised frame


class _Frame:
    """Image-normalised cameras in a frame where the reference camera is [I | 0]."""

    def __init__(self, P: np.ndarray, sizes: np.ndarray, ref: int):
        self.N = _size_normalisation(sizes)
        Pb = self.N @ P
        Pb /= np.linalg.norm(Pb, axis=(1, 2), keepdims=True)
        G = np.linalg.inv(np.vstack([Pb[ref], _null4(Pb[ref])]))
        Pc = Pb @ G
        Pc /= np.linalg.norm(Pc[:, :, :3], axis=(1, 2), keepdims=True) / np.sqrt(3.0)
        # balance: the last columns as large as the 3x3 blocks
        a = np.linalg.norm(Pc[:, :, 3], axis=1)
        others = np.arange(len(Pc)) != ref
        big = a[others] > 1e-12
        k = float(np.median(np.sqrt(3.0) / a[others][big])) if np.any(big) else 1.0
        D = np.diag([1.0, 1.0, 1.0, k])
        self.G = G @ D
        self.Pc = Pc @ D
        self.Pc /= np.linalg.norm(self.Pc[:, :, :3], axis=(1, 2), keepdims=True) / np.sqrt(3.0)
        self.ref = ref

    def M(self, p: np.ndarray, f: float) -> np.ndarray:
        """Left 3x3 blocks of the upgraded normalised cameras for plane (p, 1), K_r = diag(f, f, 1)."""
        A, a = self.Pc[:, :, :3], self.Pc[:, :, 3]
        Kr = np.diag([f, f, 1.0])
        return (A - a[:, :, None] * p[None, None, :]) @ Kr

    def H(self, p: np.ndarray, f: float) -> np.ndarray:
        """Normalised-frame upgrade [[K_r, 0], [-p^T K_r, 1]]."""
        Kr = np.diag([f, f, 1.0])
        Hn = np.eye(4)
        Hn[:3, :3] = Kr
        Hn[3, :3] = -p @ Kr
        return Hn


def _constraint_residuals(frame: _Frame, p, f, shared: bool, o: SelfCalibOptions) -> np.ndarray:
    M = frame.M(p, f)
    fx, fy, s, u, v, ok = intrinsics_from_omega(M @ np.swapaxes(M, 1, 2))
    fm = np.sqrt(fx * fy)
    parts = [o.weight_skew * s / fm, o.weight_aspect * np.log(fx / fy),
             o.weight_principal_point * u, o.weight_principal_point * v]
    if shared:
        parts.append(o.weight_focal * np.log(fm / f))
    r = np.stack(parts, axis=1)
    r[~ok] = 10.0  # the plane at infinity through a camera: far from any solution
    return r.ravel()


def _linear_daq(frame: _Frame, f0: float, o: SelfCalibOptions) -> tuple[np.ndarray, float]:
    """Plane at infinity p and focal f from the linear DAQ estimate with a focal prior f0."""
    Pc = frame.Pc
    r1, r2, r3 = Pc[:, 0], Pc[:, 1], Pc[:, 2]
    c11, c22, c33 = _omega_coefficients(r1, r1), _omega_coefficients(r2, r2), _omega_coefficients(r3, r3)
    c12, c13, c23 = _omega_coefficients(r1, r2), _omega_coefficients(r1, r3), _omega_coefficients(r2, r3)
    nu = np.ones(len(Pc))
    q = None
    for _ in range(3):
        s = 1.0 / nu[:, None]
        rows = [5.0 * (c11 - c22) / f0 ** 2 * s, 10.0 * c12 / f0 ** 2 * s, 10.0 * c13 / f0 * s, 10.0 * c23 / f0 * s,
                (c11 / f0 ** 2 - c33) * s / 9.0, (c22 / f0 ** 2 - c33) * s / 9.0]
        A = np.concatenate(rows, axis=0)
        q = np.linalg.svd(A)[2][-1]
        nu_new = np.abs(c33 @ q)
        if not np.all(nu_new > 1e-12):
            break
        nu = nu_new / np.median(nu_new)
    Q = _unpack_q(q)
    if np.trace(Q[:3, :3]) < 0:
        Q = -Q
    lam, V = np.linalg.eigh(Q)
    lam[np.argmin(np.abs(lam))] = 0.0
    lam = np.maximum(lam, 0.0)
    Q = (V * lam) @ V.T
    Om = Q[:3, :3]
    try:
        p = -np.linalg.solve(Om, Q[:3, 3])
    except np.linalg.LinAlgError:
        return np.zeros(3), f0
    fx, fy, *_rest, ok = intrinsics_from_omega(Om[None])
    f = float(np.sqrt(fx[0] * fy[0])) if ok[0] else f0
    if not np.all(np.isfinite(p)):
        return np.zeros(3), f0
    return p, f


def _solve_p(frame, p0, f, shared, o):
    r = least_squares(lambda x: _constraint_residuals(frame, x, f, shared, o), p0, method="lm", xtol=1e-12, ftol=1e-12)
    return r.x, float(r.cost)


def _solve_pf(frame, p0, f0, shared, o):
    def fun(x):
        return _constraint_residuals(frame, x[:3], float(np.exp(x[3])), shared, o)

    r = least_squares(fun, np.r_[p0, np.log(f0)], method="lm", xtol=1e-12, ftol=1e-12)
    return r.x[:3], float(np.exp(r.x[3])), float(r.cost)


# ---------------------------------------------------------------------------
# the Euclidean adjustment at a fixed calibration


class _EuclideanModel:
    """Residuals in pixels of K_i R_i [I | -C_i] X_j; pose updates on the left.

    The intrinsics are shared: theta = (f, du, dv) in units of s_i = max(w_i, h_i),
    K_i = [[f s_i, 0, w_i / 2 + du s_i], [0, f s_i, h_i / 2 + dv s_i], [0, 0, 1]].
    `free` lists the entries of theta that are refined (global parameters).
    """

    def __init__(self, sizes, cam, pt, xy, free=()):
        self.s = sizes.max(axis=1)
        self.c = 0.5 * sizes
        self.cam, self.pt, self.xy = cam, pt, xy
        self.free = list(free)

    def K(self, theta):
        f, du, dv = theta
        K = np.zeros((len(self.s), 3, 3))
        K[:, 0, 0] = K[:, 1, 1] = f * self.s
        K[:, 0, 2] = self.c[:, 0] + du * self.s
        K[:, 1, 2] = self.c[:, 1] + dv * self.s
        K[:, 2, 2] = 1.0
        return K

    def _y(self, R, C, X):
        Xk = X[self.pt]
        return np.einsum("kij,kj->ki", R[self.cam], Xk[:, :3] - Xk[:, 3:] * C[self.cam]), Xk

    def evaluate(self, state):
        R, C, X, theta = state
        y, _ = self._y(R, C, X)
        x = np.einsum("kij,kj->ki", self.K(theta)[self.cam], y)
        z = np.where(np.abs(x[:, 2]) < 1e-300, 1e-300, x[:, 2])
        return x[:, :2] / z[:, None] - self.xy

    def linearise(self, state):
        R, C, X, theta = state
        self.uX = householder_to_last(X)
        y, Xk = self._y(R, C, X)
        Kc = self.K(theta)[self.cam]
        x = np.einsum("kij,kj->ki", Kc, y)
        z = np.where(np.abs(x[:, 2]) < 1e-300, 1e-300, x[:, 2])
        uv = x[:, :2] / z[:, None]
        # d(pixel)/dy for K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]: (f / y2) [[1, 0, -y0/y2], [0, 1, -y1/y2]]
        fy = Kc[:, 0, 0] / y[:, 2]
        Jy = np.zeros((len(z), 2, 3))
        Jy[:, 0, 0] = Jy[:, 1, 1] = fy
        Jy[:, :, 2] = -(y[:, :2] / y[:, 2:]) * fy[:, None]
        Rc = R[self.cam]
        Jw = np.cross(y[:, None, :], Jy)  # -Jy [y]x: row a -> y x a
        JR = np.matmul(Jy, Rc)
        Jc = np.concatenate([Jw, -JR * Xk[:, 3, None, None]], axis=2)
        Jp4 = np.concatenate([JR, -np.matmul(JR, C[self.cam][:, :, None])], axis=2)  # Jy R [I | -C]
        Jp = tangent_jacobian(Jp4, self.uX[self.pt])
        e = uv - self.xy
        if not self.free:
            return e, Jc, Jp
        sk = self.s[self.cam]
        cols = {0: (uv - Kc[:, :2, 2]) / theta[0],
                1: np.stack([sk, np.zeros_like(sk)], axis=1),
                2: np.stack([np.zeros_like(sk), sk], axis=1)}
        Jg = np.stack([cols[k] for k in self.free], axis=2)
        return e, Jc, Jp, Jg

    def retract(self, state, dc, dp, dg=None):
        R, C, X, theta = state
        w = dc[:, :3]
        th = np.linalg.norm(w, axis=1)
        k = skew(w)
        ts = np.where(th > 1e-12, th, 1.0)
        a = np.where(th > 1e-12, np.sin(ts) / ts, 1.0)
        b = np.where(th > 1e-12, (1.0 - np.cos(ts)) / ts ** 2, 0.5)
        E = np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)
        Xn = X + tangent_step(self.uX, dp)
        Xn /= np.linalg.norm(Xn, axis=1, keepdims=True)
        theta = np.array(theta, float)
        if dg is not None:
            theta[self.free] += dg
        return project_to_so3(E @ R), C + dc[:, 3:], Xn, theta


def euclidean_adjust(sizes, theta, R, C, Xh, cam, pt, xy, free=(), prior_sigma=None, huber_px=1.0,
                     max_iterations=50, tolerance=1e-7, cancel=None, prior_mean=None):
    """Bundle adjustment of poses, points and the shared intrinsics entries `free`
    of theta = (f, du, dv) (see `_EuclideanModel`), with an optional Gaussian
    prior: std prior_sigma per free entry, mean prior_mean (default 0 for the
    principal point offsets and the start for f).

    Observations (cam, pt, xy in pixels); Xh (N, 4) homogeneous points.
    Returns (R, C, Xh, theta, robust cost (with the prior), LMReport).
    """
    order = np.argsort(cam, kind="stable")
    cam, pt, xy = cam[order], pt[order], xy[order]
    model = _EuclideanModel(sizes, cam, pt, xy, free)
    X0 = Xh / np.linalg.norm(Xh, axis=1, keepdims=True)
    theta = np.asarray(theta, float)
    offset = None
    if prior_sigma is not None and len(free):
        mean = prior_mean if prior_mean is not None else tuple(0.0 if k > 0 else theta[k] for k in free)
        offset = tuple(theta[k] - mu for k, mu in zip(free, mean))
    settings = LMSettings(huber=huber_px, max_iterations=max_iterations, function_tolerance=tolerance,
                          parameter_tolerance=1e-12, global_prior_sigma=prior_sigma if len(free) else None,
                          global_prior_offset=offset)
    (R, C, X, theta), rep = schur_levenberg_marquardt(model.linearise, model.evaluate, model.retract,
                                                      (R, C, X0, theta), cam, pt, len(R), len(X0),
                                                      settings, cancel=cancel, label="Euclidean bundle adjustment")
    return R, C, X, theta, rep.cost_final, rep


# ---------------------------------------------------------------------------
# the stage


def _similarity_to_reference(R, C, ref):
    """4x4 S (world -> new world) putting camera ref at the origin with R = I and
    the median distance from it to the other cameras at 1."""
    d = np.linalg.norm(C - C[ref], axis=1)
    d = d[(np.arange(len(C)) != ref) & np.isfinite(d)]
    s = float(np.median(d)) if len(d) and np.median(d) > 1e-12 else 1.0
    S = np.eye(4)
    S[:3, :3] = R[ref] / s
    S[:3, 3] = -R[ref] @ C[ref] / s
    return S


def _cheirality(R, C, Xh, cam, pt):
    """Fraction of observations (cam, pt) with a positive depth (finite points and cameras only)."""
    placed = np.isfinite(C[cam]).all(axis=1)
    cam, pt = cam[placed], pt[placed]
    X = Xh[pt]
    depth = np.einsum("kj,kj->k", R[cam, 2], X[:, :3] - X[:, 3:] * C[cam]) * np.sign(X[:, 3])
    fin = np.abs(X[:, 3]) > 1e-12 * np.linalg.norm(X, axis=1)
    if not np.any(fin):
        return 1.0
    return float(np.mean(depth[fin] > 0))


def _upgrade_from(frame: _Frame, P, p, f, reg_idx, Xh, obs):
    """K, R, C, points (homogeneous) and H for plane p and focal f, cheirality resolved."""
    H = frame.G @ frame.H(p, f)
    Pm = P[reg_idx] @ H
    K, R, C, ok = decompose(Pm)
    Xm = None if Xh is None else Xh @ np.linalg.inv(H).T
    frac = 1.0
    if Xm is not None:
        frac = _cheirality(R, C, Xm, *obs)
        if frac < 0.5:
            H = H @ np.diag([1.0, 1.0, 1.0, -1.0])
            Xm = Xm * np.array([1.0, 1.0, 1.0, -1.0])
            C = -C
            frac = 1.0 - frac
    # canonical similarity: reference camera at the origin, unit scale
    S = _similarity_to_reference(R, C, frame.ref)
    Sinv = np.linalg.inv(S)
    H = H @ Sinv
    R = R @ R[frame.ref].T
    C = C @ S[:3, :3].T + S[:3, 3]
    if Xm is not None:
        Xm = Xm @ S.T
    return H, K, R, C, Xm, frac, ok


COST_TIE = 1e-3  # relative: starts whose costs differ by less are equally supported by the data


def _least_cost(candidates: list[tuple]) -> tuple:
    """The (cost, frac, p, f, ...) of least cost; among starts tied within COST_TIE, the one of median focal.

    Near a critical motion the cost is flat along the focal length: on 10
    KITTI frames turning 0.5 degrees, 18 starts ended within 1e-3 of one
    another with focals spread over four orders of magnitude, and which was
    least hung on the last digits (the metric result turned 0.3 degrees on
    one BLAS and 1.8 on another). The cost cannot choose there; the median
    of the tied starts does not move with the rounding.
    """
    best = min(c[0] for c in candidates)
    tied = sorted((c for c in candidates if c[0] <= best + COST_TIE * abs(best)), key=lambda c: c[3])
    return tied[(len(tied) - 1) // 2]


# The best start may put its plane at infinity through a few cameras' centres. On a 1000-camera KITTI
# trajectory after projective BA, 7 to 11 cameras had no pose under each start, all of them in two runs
# (frames 40-47 and 870-876) where the trajectory passes along the same street a second time, and with them
# every start was dropped. Such cameras are left unregistered and the rest upgraded again, at most this
# many times (that trajectory took three).
MAX_UPGRADE_PASSES = 5


def metric_upgrade(P: np.ndarray, sizes: np.ndarray, X: np.ndarray | None = None, tracks: Tracks | None = None,
                   options: SelfCalibOptions = SelfCalibOptions(), progress=None, cancel=None,
                   _unplaced: int = 0, _passes: int = 0) -> MetricUpgrade:
    """Upgrade projective cameras P (n, 3, 4, pixels, NaN = unregistered) to metric.

    sizes (n, 2): image width and height. X ((N, 3) or (N, 4)) resolves the
    point reflection by cheirality; with tracks (observations of X), the
    cheirality count uses the observed pairs and near-critical motion gets the
    Euclidean focal search (see the module docstring). Cameras that the chosen
    upgrade cannot place (see MAX_UPGRADE_PASSES) come back unregistered,
    and info["unplaced"] counts them.
    """
    P = np.asarray(P, float)
    sizes = np.asarray(sizes, float)
    if P.ndim != 3 or P.shape[1:] != (3, 4) or sizes.shape != (len(P), 2):
        raise InputError(f"need cameras (n, 3, 4) and sizes (n, 2), got {P.shape} and {sizes.shape}")
    reg = np.all(np.isfinite(P), axis=(1, 2)) & (np.linalg.norm(np.nan_to_num(P), axis=(1, 2)) > 0)
    reg_idx = np.flatnonzero(reg)
    n_reg = len(reg_idx)
    if n_reg < 3:
        raise ReconstructionError("self-calibration needs at least three registered cameras")
    shared = options.shared_focal
    if shared is None:
        shared = bool(np.all(sizes[reg_idx] == sizes[reg_idx[0]]))
    Xh = None if X is None else as_homogeneous(X)
    ref = 0
    frame = _Frame(P[reg_idx], sizes[reg_idx], ref)
    # observations for the cheirality count
    if Xh is not None:
        if tracks is not None:
            m = reg[tracks.image]
            reg_pos = -np.ones(len(P), dtype=int)
            reg_pos[reg_idx] = np.arange(n_reg)
            obs = (reg_pos[tracks.image[m]], tracks.track[m])
        else:
            cc, pp = np.meshgrid(np.arange(n_reg), np.arange(len(Xh)), indexing="ij")
            obs = (cc.ravel(), pp.ravel())
        good = np.all(np.isfinite(Xh[obs[1]]), axis=1)
        obs = (obs[0][good], obs[1][good])
    else:
        obs = None

    # multi-start algebraic upgrade
    candidates = []
    for f0 in options.focal_guesses:
        if cancel is not None and cancel():
            raise Cancelled("metric upgrade cancelled")
        p0, f_lin = _linear_daq(frame, f0, options)
        for fs in {f0, f_lin} if np.isfinite(f_lin) and 0.05 < f_lin < 20 else {f0}:
            p, f, cost = _solve_pf(frame, p0, fs, shared, options)
            if not (np.all(np.isfinite(p)) and np.isfinite(f) and f > 0):
                continue
            _, _, R, C, Xm, frac, _ = _upgrade_from(frame, P, p, f, reg_idx, Xh, obs)
            placed = np.isfinite(C).all(axis=1)
            if np.count_nonzero(placed) >= 3:
                candidates.append((cost, frac, p, f, placed))
    if not candidates:
        raise ReconstructionError("self-calibration failed: no start converged")
    pool = [c for c in candidates if c[4].all()] or candidates  # starts that place every camera, if any
    best_frac = max(c[1] for c in pool)
    admissible = [c for c in pool if c[1] >= best_frac - 0.02]
    cost, frac, p, f, placed = _least_cost(admissible)
    unplaced = ~placed
    if unplaced.any():
        # the start's plane at infinity runs through these cameras' centres: the others, again without them
        if _passes + 1 >= MAX_UPGRADE_PASSES or n_reg - int(unplaced.sum()) < 3:
            raise ReconstructionError(f"self-calibration failed: after {_passes + 1} pass(es) its best start still "
                                      f"leaves {int(unplaced.sum())} of {n_reg} cameras without a finite pose")
        P = P.copy()
        P[reg_idx[unplaced]] = np.nan
        return metric_upgrade(P, sizes, X, tracks, options, progress, cancel,
                              _unplaced=_unplaced + int(unplaced.sum()), _passes=_passes + 1)
    if progress is not None:
        progress(0.3, f"self-calibration: focal {f * sizes[reg_idx].max(axis=1).mean():.1f} px, cost {cost:.3g}")
    H, K, R, C, Xm, frac, ok = _upgrade_from(frame, P, p, f, reg_idx, Xh, obs) if obs is not None else \
        _upgrade_from(frame, P, p, f, reg_idx, None, None)
    smax = sizes[reg_idx].max(axis=1)
    info = {"shared_focal": shared, "constraint_cost": cost, "cheirality": frac if obs is not None else float("nan"),
            "refined": False, "unplaced": _unplaced,
            "candidates": [(float(c[0]), float(c[1]), float(c[3])) for c in candidates],
            "focal_algebraic_px": float(f * smax[ref])}
    max_rot = float(np.max(rotation_angle_deg(R @ R[ref].T)))
    info["max_rotation_deg"] = max_rot
    focal = f * smax if shared else np.sqrt(K[:, 0, 0] * K[:, 1, 1])  # pixels

    search = options.focal_search
    if search not in ("auto", "always", "never"):
        raise ValueError(f"focal_search must be auto, always or never, not {search!r}")
    near_critical = max_rot < options.critical_rotation_deg
    info["near_critical"] = near_critical
    # an algebraic focal length outside the searched range is no estimate, and the rotations of its
    # upgrade say nothing of the motion: the grid decides (KITTI every fifth frame, uncalibrated, gave
    # 0.3 px under one BLAS kernel and 59 px under another, and only the first went on to the grid)
    in_range = bool(options.focal_range[0] <= f <= options.focal_range[1])
    info["algebraic_focal_in_range"] = in_range
    if search != "never" and tracks is not None and Xh is not None:
        if shared:
            grid = search == "always" or near_critical or not in_range
            res = _focal_search(frame, P, reg_idx, sizes, Xh, tracks, reg, p, f, options, progress, cancel, grid)
            if res is not None:
                H, K, R, C, Xm, f_best, info_s = res
                info.update(info_s)
                focal = f_best * smax
        else:
            info["focal_search_skipped"] = "per-image focal lengths"

    n = len(P)
    Kf, Rf, Cf = np.full((n, 3, 3), np.nan), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    Kf[reg_idx], Rf[reg_idx], Cf[reg_idx] = K, R, C
    foc = np.full(n, np.nan)
    foc[reg_idx] = focal
    Kp = np.full((n, 3, 3), np.nan)
    Kp[reg_idx] = 0.0
    Kp[reg_idx, 0, 0] = Kp[reg_idx, 1, 1] = focal
    Kp[reg_idx, :2, 2] = K[:, :2, 2] if info["refined"] else 0.5 * sizes[reg_idx]
    Kp[reg_idx, 2, 2] = 1.0
    if Xm is None:
        pts = np.full((0 if X is None else len(X), 3), np.nan)
    else:
        w = Xm[:, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            pts = Xm[:, :3] / w
        pts[~(np.abs(w[:, 0]) > 1e-12 * np.linalg.norm(Xm, axis=1))] = np.nan
    return MetricUpgrade(H=H, K=Kf, R=Rf, C=Cf, points=pts, focal=foc, registered=reg, K_pinhole=Kp, info=info)


def _focal_search(frame, P, reg_idx, sizes, Xh, tracks, reg, p_alg, f_alg, o: SelfCalibOptions, progress, cancel,
                  grid_search: bool = True):
    """Choose the shared focal length by the Euclidean reprojection error.

    Grid: for each f of a log grid over `focal_range`, the algebraic upgrade
    with f fixed (or the nearest solution already found, whichever starts
    lower) is refined by a Euclidean bundle adjustment of poses, points and
    the principal point (with its prior) at that f, on a subset of at most
    `search_tracks` tracks; its cost is the profile of f. Then one joint
    adjustment with f free on all tracks, from the best grid point: its
    Gauss-Newton steps go straight down the nearly quadratic valley of f,
    which is the profile's minimum without more profile evaluations.
    Without grid_search (general motion, where the constraints already fix f)
    the joint adjustment starts from the algebraic upgrade.
    """
    n_reg = len(reg_idx)
    reg_pos = -np.ones(len(P), dtype=int)
    reg_pos[reg_idx] = np.arange(n_reg)
    m = reg[tracks.image]
    cam, trk, xy = reg_pos[tracks.image[m]], tracks.track[m], tracks.xy[m]
    cnt = np.bincount(trk, minlength=tracks.n_tracks)
    usable = (cnt >= 2) & np.all(np.isfinite(Xh), axis=1)
    keep = usable[trk]
    cam, trk, xy = cam[keep], trk[keep], xy[keep]
    pts, pt = np.unique(trk, return_inverse=True)
    if len(pts) < 10:
        return None
    # the grid's subset of tracks (deterministic)
    if len(pts) > o.search_tracks:
        sub = np.sort(np.random.default_rng(0).choice(len(pts), size=o.search_tracks, replace=False))
    else:
        sub = np.arange(len(pts))
    in_sub = np.zeros(len(pts), bool)
    in_sub[sub] = True
    ms = in_sub[pt]
    remap = -np.ones(len(pts), dtype=int)
    remap[sub] = np.arange(len(sub))
    cam_s, pt_s, xy_s, trk_s = cam[ms], remap[pt[ms]], xy[ms], trk[ms]
    smax = sizes[reg_idx].max(axis=1)
    sig = o.principal_point_sigma
    free = () if sig == 0 else (1, 2)
    prior = None if (sig is None or sig == 0) else (sig, sig)
    order = np.argsort(cam_s, kind="stable")
    probe = _EuclideanModel(sizes[reg_idx], cam_s[order], pt_s[order], xy_s[order])
    memo = {}

    def evaluate(logf):
        key = round(float(logf), 9)
        if key in memo:
            return memo[key][0]
        if cancel is not None and cancel():
            raise Cancelled("focal search cancelled")
        f = float(np.exp(logf))
        p, c1 = _solve_p(frame, p_alg, f, True, o)
        p2, c2 = _solve_p(frame, _linear_daq(frame, f, o)[0], f, True, o)
        p = p if c1 <= c2 else p2
        H, _K, R, C, Xm, _frac, _ok = _upgrade_from(frame, P, p, f, reg_idx, Xh, (cam_s, trk_s))
        starts = [(R, C, Xm[pts[sub]], np.array([f, 0.0, 0.0]))]
        done = [k for k in memo if memo[k][1] is not None]
        if done:
            _c, (_H, Rn, Cn, Xn, _f, _p, thn) = memo[min(done, key=lambda k: abs(k - logf))]
            starts.append((Rn, Cn, Xn, np.array([f, thn[1], thn[2]])))
        # a start whose plane at infinity runs through a camera's centre leaves it no pose: not a start
        init = [robust_cost(probe.evaluate((s[0], s[1], s[2] / np.linalg.norm(s[2], axis=1, keepdims=True), s[3])),
                            o.huber_px) if np.isfinite(s[0]).all() and np.isfinite(s[1]).all() else np.inf
                for s in starts]
        if not np.isfinite(min(init)):
            memo[key] = (np.inf, None)
            return np.inf
        R0, C0, X0, th0 = starts[int(np.argmin(init))]
        Rb, Cb, Xb, th, cost, rep = euclidean_adjust(sizes[reg_idx], th0, R0, C0, X0, cam_s, pt_s, xy_s, free, prior,
                                                     o.huber_px, o.ba_iterations, tolerance=1e-6)
        memo[key] = (cost, (H, Rb, Cb, Xb, f, p, th))
        return cost

    if not grid_search:
        _H, _K, Rg, Cg, _Xm, _frac, _ok = _upgrade_from(frame, P, p_alg, f_alg, reg_idx, Xh, (cam, trk))
        f_grid, th = f_alg, np.array([f_alg, 0.0, 0.0])
        return _joint(frame, P, reg_idx, sizes, Xh, cam, pt, xy, pts, Rg, Cg, th, free, prior, o, f_alg,
                      {"refined": True, "focal_grid_search": False})
    lo, hi = np.log(o.focal_range[0]), np.log(o.focal_range[1])
    grid = np.linspace(lo, hi, o.focal_grid)
    costs = []
    for k, g in enumerate(grid):
        costs.append(evaluate(g))
        if progress is not None:
            progress(0.3 + 0.5 * (k + 1) / len(grid), f"focal search: {np.exp(g) * smax[0]:.0f} px")
    costs = np.array(costs)
    if not np.isfinite(costs).any():
        return None
    b = int(np.argmin(costs))
    _c, (_H, Rg, Cg, _Xg, f_grid, _p, th) = memo[round(float(grid[b]), 9)]
    # how well the images fix f: the profile's curvature in log f around its
    # minimum, against the noise level (cost / observations), scaled from the
    # grid's subset to all tracks. Approximate: a coarse grid, one parabola.
    std_rel = np.inf
    if 0 < b < len(grid) - 1 and np.isfinite(costs[b - 1]) and np.isfinite(costs[b + 1]):
        h = grid[1] - grid[0]
        curv = (costs[b - 1] - 2 * costs[b] + costs[b + 1]) / (2 * h * h)
        sigma2 = costs[b] / max(len(cam_s), 1)
        if curv > 0:
            std_rel = float(np.sqrt(sigma2 / (2 * curv)) * np.sqrt(len(cam_s) / len(cam)))
    info = {"refined": True, "focal_grid_search": True,
            "focal_profile": [(float(np.exp(g) * smax[0]), float(c)) for g, c in zip(grid, costs)],
            "focal_grid_px": float(f_grid * smax[0]), "search_tracks": int(len(sub)),
            "focal_std_rel": std_rel, "focal_at_bound": bool(b in (0, len(grid) - 1))}
    return _joint(frame, P, reg_idx, sizes, Xh, cam, pt, xy, pts, Rg, Cg, th, free, prior, o, f_alg, info)


def _joint(frame, P, reg_idx, sizes, Xh, cam, pt, xy, pts, Rg, Cg, th, free, prior, o, f_alg, info):
    """All points against the poses (Rg, Cg), then one Euclidean adjustment of
    poses, points, f and the principal point (under its prior).

    f has a weak prior (std focal_prior_sigma, relative) at the algebraic
    estimate f_alg when that is inside focal_range: negligible when the images
    fix f (a few percent), it keeps f at the constraint-based value when they
    do not, instead of wherever a flat profile happens to bottom out."""
    smax = sizes[reg_idx].max(axis=1)
    probe_all = _EuclideanModel(sizes[reg_idx], cam, pt, xy)
    K = probe_all.K(th)
    Pm = K @ np.concatenate([Rg, -(Rg @ Cg[:, :, None])], axis=2)
    X0 = refine_points(Pm, _dlt(Pm, cam, pt, xy, len(pts)), cam, pt, xy, np.ones(len(cam)), o.huber_px)
    use_fp = o.focal_prior_sigma is not None and o.focal_range[0] <= f_alg <= o.focal_range[1]
    f_sig = o.focal_prior_sigma * f_alg if use_fp else 1e6
    pri = (f_sig,) + (prior if prior is not None else (1e6,) * len(free))
    mean = (f_alg if use_fp else th[0],) + (0.0,) * len(free)
    # the relative tolerance of the grid's adjustments and of Ceres's BA, which refines all of this again:
    # 1e-7 took 21 / 34 iterations on Golden Statue / Sphinx where 1e-6 took 13 / 18, to the same cost
    # within 1e-6 of itself
    j = joint_observations(cam, pt)  # long tracks: the points' later triangulation uses all their views
    j = slice(None) if j is None else j
    Rb, Cb, Xb, th, cost, rep = euclidean_adjust(sizes[reg_idx], th, Rg, Cg, X0, cam[j], pt[j], xy[j], (0,) + free,
                                                 pri, o.huber_px, 2 * o.ba_iterations, tolerance=1e-6, prior_mean=mean)
    f = float(th[0])
    K = probe_all.K(th)
    # the adjustment moved the gauge a little: back to the canonical frame
    S = _similarity_to_reference(Rb, Cb, frame.ref)
    Rb = Rb @ Rb[frame.ref].T
    Cb = Cb @ S[:3, :3].T + S[:3, 3]
    Xm = np.full((len(Xh), 4), np.nan)
    Xm[pts] = Xb @ S.T
    # H: least-squares fit of P_i H ~ K_i R_i [I | -C_i]
    Pm = K @ np.concatenate([Rb, -(Rb @ Cb[:, :, None])], axis=2)
    H, fit = _fit_h(P[reg_idx], Pm)
    info = dict(info, euclidean_cost=float(cost), H_fit=fit, focal_px=float(f * smax[0]),
                joint_iterations=rep.iterations,
                principal_point_offset_px=(float(th[1] * smax[0]), float(th[2] * smax[0])))
    return H, K, Rb, Cb, Xm, f, info


def _fit_h(P: np.ndarray, Pm: np.ndarray):
    """H (4x4) minimising sum_i |P_i H - l_i Pm_i|, all cameras unit norm; and its relative error."""
    Pn = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    Pmn = Pm / np.linalg.norm(Pm, axis=(1, 2), keepdims=True)
    n = len(P)
    # vec(P H) (row-major) = kron(P, I4) vec(H) (row-major)
    A = np.zeros((12 * n, 16 + n))
    for i in range(n):  # n small blocks: cameras, not points
        A[12 * i:12 * (i + 1), :16] = np.kron(Pn[i], np.eye(4))
        A[12 * i:12 * (i + 1), 16 + i] = -Pmn[i].ravel()
    v = np.linalg.svd(A)[2][-1]
    H = v[:16].reshape(4, 4)
    lam = v[16:]
    r = np.linalg.norm(A @ v) / max(np.linalg.norm(lam), 1e-300)
    return H / np.linalg.norm(H), float(r / np.sqrt(n))
