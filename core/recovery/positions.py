"""Camera centres from known rotations and the tracks: the scale that long collinear chains lose.

Stitching fixes the relative scale of neighbouring triplets from their own
3-view matches only. Along a long, nearly straight sequence those ratios
multiply, so their noise becomes a drift that bundle adjustment, being local,
does not undo (measured: 100 KITTI-trajectory cameras, 0.5 px noise and 10 %
outlier matches gave 11 m mean error before BA and 26 m after). Every track
seen by many cameras ties the scale together, so here all centres C and
points X are solved at once, with the averaged rotations held fixed:

    minimise  sum_ij  w_ij |(I - v_ij v_ij^T)(X_j - C_i)|^2

where v_ij is the world bearing of observation (i, j). With w_ij = 1 / d_ij^2
(d the current depth) the residual is the angle between bearing and ray, and a
Cauchy factor on that angle discounts wrong matches; the weights are updated
from each solution (IRLS). The points are eliminated per point (3x3 blocks),
leaving a sparse 3n x 3n camera system. IRLS only starts the solve: its
fixed point, with the weights held at the last depths, is not the angle
cost's minimum, and on forward motion the difference is a drift of scale
along the road (`_true_angle_minimum`), so Levenberg-Marquardt on the angle
residuals themselves ends it. The gauge: the first camera stays at
the origin of the solve, and the distance from it to the farthest camera along
their initial direction keeps its initial value (without it the minimum is
all cameras at one point). Calibrated models only; the
uncalibrated path has no rotations before the metric upgrade.

That solve needs a start near the answer: it measures the angle between a
ray and a line, so it cannot tell a point in front of a camera from one
behind it, and from a poor start (R4's stitched centres on 45 cameras, 3 m
off) it folded the chain onto one camera. A second start therefore comes from
a few rounds of the bearing cost of BATA (Zhuang, Cheong and Lee, "Baseline
desensitizing in translation averaging", CVPR 2018), which GLOMAP also uses:
sum_ij |d_ij (X_j - C_i) - v_ij|^2 with a scale d_ij >= 0 per observation,
alternating between the d_ij (closed form) and the positions (a sparse n x n
system, the points eliminated). It has no gauge to collapse against, and a
point behind its camera pays for it; from R4's poor start it led the angle
solve to 0.005 m. It is no cure-all: its rounds converge slowly, and on
forward motion it can bunch the cameras with the points far off (from VC's
good start on 500 cameras it gave 14 m where the angle solve alone gave
121 m, and neither is right). So the caller tries both starts and keeps
whichever, the stitched model included, reprojects best; for VC and GESFM
only among the re-solves that keep every camera's triplets' shapes within a
factor of 3: the angle cost cannot see cameras clump (on that trajectory
both starts pulled the 50 cameras of a curve onto one point, and still
reprojected better than the stitched model).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..tracks import Tracks


def world_bearings(R: np.ndarray, K: np.ndarray, tracks: Tracks) -> np.ndarray:
    """Unit directions, in the world frame, of every observation."""
    i = tracks.image
    x = np.c_[tracks.xy, np.ones(len(i))]
    ray = np.einsum("kij,kj->ki", np.linalg.inv(K)[i], x)
    ray = np.einsum("kji,kj->ki", R[i], ray)  # R^T ray: camera to world
    return ray / np.linalg.norm(ray, axis=1, keepdims=True)


class _CameraSystem:
    """The cameras' reduced system of observations (i, j): S = Hcc - Hcx Hxx^-1 Hxc, the points eliminated.

    With b x b blocks Q_o per observation (Hcx has -Q_o at (i, j)), S is
    blockdiag(sum Q_o) - A B^T, where A and B hold Q_o Hxx_j^-1 and Q_o at
    (i, j) as block-sparse rows, one per camera: one product of 3x3 blocks,
    where the same product of scalar sparse matrices took 3.6 times as long
    at 500 cameras (and the old way, through Hxx^-1 as a sparse matrix, two
    of them). The observations must be sorted by camera.
    """

    def __init__(self, i: np.ndarray, j: np.ndarray, n: int, N: int):
        if np.any(np.diff(i) < 0):
            raise ValueError("observations must be sorted by camera")
        self.i, self.j, self.n, self.N = i, j, n, N
        self.indptr = np.r_[0, np.cumsum(np.bincount(i, minlength=n))]
        ones, k = np.ones(len(i)), np.arange(len(i))
        # sums per camera and per point, of all entries of a block at once (a bincount per entry took a
        # sixth of the solve at 100 cameras)
        self._by_camera = sp.csr_matrix((ones, k, self.indptr), shape=(n, len(i)))
        self._by_point = sp.csr_matrix((ones, (j, k)), shape=(N, len(i)))

    def per_camera(self, blocks: np.ndarray) -> np.ndarray:
        """Per-camera sums of per-observation blocks (k, ...)."""
        return (self._by_camera @ blocks.reshape(len(blocks), -1)).reshape((self.n,) + blocks.shape[1:])

    def per_point(self, blocks: np.ndarray) -> np.ndarray:
        """Per-point sums of per-observation blocks (k, ...)."""
        return (self._by_point @ blocks.reshape(len(blocks), -1)).reshape((self.N,) + blocks.shape[1:])

    def reduced(self, Q: np.ndarray, Hxx_inv: np.ndarray) -> sp.csr_matrix:
        """S for blocks Q (k, b, b) and the points' Hxx^-1 (N, b, b)."""
        b, n = Q.shape[1], self.n
        shape = (b * n, b * self.N)
        A = sp.bsr_matrix((np.matmul(Q, Hxx_inv[self.j]), self.j, self.indptr), shape=shape)
        B = sp.bsr_matrix((Q, self.j, self.indptr), shape=shape)
        Hcc = sp.bsr_matrix((self.per_camera(Q), np.arange(n), np.arange(n + 1)), shape=(b * n, b * n))
        return (Hcc - A @ B.T).tocsr()

    def to_cameras(self, Q: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Hcx y for per-point vectors y (N, b): (n, b)."""
        return -self.per_camera(np.einsum("kab,kb->ka", Q, y[self.j]))

    def to_points(self, Q: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Hxc c for per-camera vectors c (n, b): (N, b)."""
        return -self.per_point(np.einsum("kab,kb->ka", Q, c[self.i]))


def _bearing_start(i, j, v, C, X, unseen, system: _CameraSystem, iterations: int = 30):
    """A few rounds of min sum |d_ij (X_j - C_i) - v_ij|^2 (d_ij >= 0), camera 0 fixed; see the module docstring.

    For fixed d every weight is isotropic (d^2 I), so the points drop out
    per point and the cameras' system is one sparse n x n matrix for all
    three coordinates. d_ij has a floor of a tenth of its value for a point
    on the ray, so that a point behind its camera is still pulled round.
    """
    n, N = len(C), len(X)
    C, X = C.copy(), X.copy()
    free = np.arange(n) != 0
    for _ in range(iterations):
        r = X[j] - C[i]
        rr = np.maximum(np.einsum("ki,ki->k", r, r), 1e-300)
        d = np.maximum(np.einsum("ki,ki->k", r, v), 0.1 * np.sqrt(rr)) / rr
        res = np.linalg.norm(d[:, None] * r - v, axis=1)
        w = 1.0 / (1.0 + (res / (3.0 * max(1.4826 * float(np.median(res)), 1e-9))) ** 2)  # Cauchy
        a, g = w * d * d, (w * d)[:, None] * v
        hx = np.bincount(j, weights=a, minlength=N) + 1e-300
        gx, gc = system.per_point(g), -system.per_camera(g)
        S = system.reduced(a[:, None, None], 1.0 / hx[:, None, None])
        # B y = sum of a_o y_j at camera i, B the n x N matrix of the a_o (the same coupling for all coordinates)
        rhs = gc + system.per_camera(a[:, None] * (gx / hx[:, None])[j]) - S[:, [0]] @ C[[0]]
        Sf = S[free][:, free]
        Sf = Sf + 1e-12 * max(float(Sf.diagonal().mean()), 1e-300) * sp.identity(Sf.shape[0])
        C[free] = spla.splu(sp.csc_matrix(Sf)).solve(rhs[free])
        X_new = (gx + system.per_point(a[:, None] * C[i])) / hx[:, None]
        X = np.where(unseen[:, None], X, X_new)
    return C, X


def _angle_residuals(i, j, v, C, X):
    """Each observation's offset e = X_j - C_i, its length d, and the angle residual r = (I - v v^T) e / d."""
    e = X[j] - C[i]
    d = np.linalg.norm(e, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (e - v * np.einsum("ki,ki->k", v, e)[:, None]) / d[:, None]
    return e, d, r


def _solve_in_gauge(S, b: np.ndarray, free: np.ndarray, a: np.ndarray, D: float) -> np.ndarray:
    """argmin c^T S c - 2 b^T c subject to a^T c = D, over the free coordinates (the others 0), as (n, 3)."""
    lu = spla.splu(sp.csc_matrix(S[free][:, free]))
    y_a, y_b = lu.solve(a), lu.solve(b[free])
    c = np.zeros(len(free))
    c[free] = y_b + (D - a @ y_b) / (a @ y_a) * y_a
    return c.reshape(-1, 3)


def _true_angle_minimum(i, j, v, C, X, unseen, free, a, system: _CameraSystem, iterations: int = 20,
                        tol: float = 1e-5):
    """Levenberg-Marquardt on the angle residuals themselves, from the reweighted solve's end (see refine_positions).

    The reweighted solve holds each weight 1/d^2 at the previous depths, so
    its fixed point is not the minimum of the angle cost: the derivative of
    the weights is missing, and what it leaves is a bias of the order of the
    noise squared, summed over all observations, along the least constrained
    direction. On forward motion that direction is a drift of scale along
    the road: on a 300-frame straight KITTI window (0.5 px noise, the true
    rotations, noise-free otherwise), the reweighted solve shrank the spacing
    from 1.006 to 0.994 of the truth along the window, 0.24 m mean error with
    every view of each track and 0.06 m with ten, where this minimum is
    0.008 m and 0.009 m (exact observations: both to 1e-9). Here r has its
    true Jacobian, (I - v v^T - r u^T) / d with u the unit offset, the same
    Cauchy factor as the reweighted solve, and the same gauge: camera 0
    fixed, and no step along `a` (free coordinates), the direction to the
    farthest camera. The points are eliminated per point, as there. It
    stops when a step moves the cameras by less than `tol` of their extent:
    on real KITTI 06 (ten frames) the Cauchy cost kept falling by 0.01 % per
    step for 20 steps of 1e-6 to 1e-7 of the extent, which cost half a
    second a run and moved nothing that the solve can resolve.
    """
    n = len(C)
    e, d, r = _angle_residuals(i, j, v, C, X)
    if not np.all(np.isfinite(r)):  # a point on its camera: nothing to differentiate; keep the solve's end
        return C, X
    sigma = max(3.0 * 1.4826 * float(np.median(np.linalg.norm(r, axis=1))), 1e-12)
    cost = lambda r: float(np.sum(np.log1p(np.einsum("ki,ki->k", r, r) / sigma ** 2)))  # noqa: E731 - Cauchy
    f, damping = cost(r), 1e-6
    for _ in range(iterations):
        w = 1.0 / (1.0 + np.einsum("ki,ki->k", r, r) / sigma ** 2)
        u = e / d[:, None]
        J = (np.eye(3)[None] - v[:, :, None] * v[:, None, :] - r[:, :, None] * u[:, None, :]) / d[:, None, None]
        Q = w[:, None, None] * np.einsum("kai,kaj->kij", J, J)  # d r / d X; d r / d C is its negative
        g = w[:, None] * np.einsum("kai,ka->ki", J, r)
        Hxx, gx = system.per_point(Q), system.per_point(g)
        gc = -system.per_camera(g)
        level = float(np.mean(np.trace(Hxx, axis1=1, axis2=2))) + 1e-300
        while True:
            Hxx_inv = np.linalg.inv(Hxx + (damping + 1e-12) * level * np.eye(3))
            S = system.reduced(Q, Hxx_inv)
            S = S + damping * float(S.diagonal().mean()) * sp.identity(3 * n)
            rhs = system.to_cameras(Q, np.einsum("kij,kj->ki", Hxx_inv, gx)) - gc
            dc = _solve_in_gauge(S, rhs.ravel(), free, a, 0.0)
            dx = -np.einsum("kij,kj->ki", Hxx_inv, gx + system.to_points(Q, dc))
            dx[unseen] = 0.0
            e2, d2, r2 = _angle_residuals(i, j, v, C + dc, X + dx)
            f2 = cost(r2) if np.all(np.isfinite(r2)) else np.inf
            if f2 <= f:
                break
            damping *= 10.0
            if damping > 1e6:  # no step lowers the cost: at the minimum to working precision
                return C, X
        C, X, e, d, r, f = C + dc, X + dx, e2, d2, r2, f2
        damping = max(damping / 10.0, 1e-12)
        if np.linalg.norm(dc) <= tol * max(np.linalg.norm(C), 1e-12):
            break
    return C, X


def refine_positions(R: np.ndarray, C: np.ndarray, K: np.ndarray, tracks: Tracks, X: np.ndarray,
                     iterations: int = 10, tol: float = 1e-8, bearing_start: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 3) and points (n_tracks, 3) of cameras with fixed rotations, from the tracks.

    `C` and `X` are the starting values (they set the depth weights and the
    gauge); with `bearing_start` they only start the BATA rounds, for a start
    that may be far off. Observations of tracks seen once are ignored. The solve minimises
    an angle, not a reprojection error, and a chain of cameras with too few
    shared points can collapse in it: callers keep the result only when the
    tracks reproject better (solver._model_from_part does).
    """
    n, N = len(C), tracks.n_tracks
    seen_twice = tracks.lengths[tracks.track] >= 2
    use = np.flatnonzero(seen_twice)[np.lexsort((tracks.track[seen_twice], tracks.image[seen_twice]))]
    i, j = tracks.image[use], tracks.track[use]  # by camera, as the cameras' system needs them
    v = world_bearings(R, K, tracks)[use]
    proj = np.eye(3)[None] - v[:, :, None] * v[:, None, :]  # (obs, 3, 3): removes the bearing direction
    origin = C[0].copy()
    C, X = C - origin, X - origin
    if len(i) == 0 or not np.linalg.norm(C, axis=1).max() > 0:
        return C + origin, X + origin
    unseen = np.bincount(j, minlength=N) == 0
    X = np.where(np.isfinite(X), X, 0.0)
    system = _CameraSystem(i, j, n, N)  # one layout for every system of this solve
    if bearing_start:
        C, X = _bearing_start(i, j, v, C, X, unseen, system)
    far = int(np.argmax(np.linalg.norm(C, axis=1)))
    D = float(np.linalg.norm(C[far]))
    free = np.repeat(np.arange(n) != 0, 3)  # camera 0 stays at the origin
    a = np.zeros(3 * n)
    a[3 * far: 3 * far + 3] = C[far] / D
    a = a[free]
    for _ in range(iterations):
        ray = X[j] - C[i]
        d = np.linalg.norm(ray, axis=1)  # finite: the points were made finite above
        scale = float(np.median(d))
        if not scale > 0:  # the points sit on their cameras (a collapsed start): no depth to weigh by
            break
        with np.errstate(invalid="ignore", divide="ignore"):  # a point on its camera: the worst angle
            angle = np.arccos(np.clip(np.nan_to_num(np.einsum("ki,ki->k", ray, v) / d, nan=-1.0), -1.0, 1.0))
        sigma = max(3.0 * float(np.median(angle)), 1e-9)
        # 1/d^2 turns the residual into an angle (capped: a camera must not win weight by closing in on
        # a wrong point); the Cauchy factor discounts wrong matches
        w = 1.0 / (np.maximum(d, 0.1 * scale) ** 2 * (1.0 + (angle / sigma) ** 2))
        Q = w[:, None, None] * proj
        # normal equations [[Hcc, Hcx], [Hxc, Hxx]]; a faint pull mu towards the current points keeps
        # the depth of nearly parallel rays (points near the epipole of forward motion) finite
        Hxx = system.per_point(Q)
        mu = 1e-9 * float(np.mean(np.trace(Hxx, axis1=1, axis2=2)))
        Hxx += mu * np.eye(3)
        Hxx_inv = np.linalg.inv(Hxx)
        pull = mu * X
        S = system.reduced(Q, Hxx_inv)
        eps = 1e-9 * float(S.diagonal().mean())  # the same faint pull for cameras left without observations
        S = S + eps * sp.identity(3 * n)
        rhs = eps * C - system.to_cameras(Q, np.einsum("kij,kj->ki", Hxx_inv, pull))
        c = _solve_in_gauge(S, rhs.ravel(), free, a, D)
        X_new = np.einsum("kij,kj->ki", Hxx_inv, pull - system.to_points(Q, c))
        X_new[unseen] = X[unseen]
        change = np.linalg.norm(c - C) / max(np.linalg.norm(C), 1e-12)
        C, X = c, X_new
        if change < tol:
            break
    C, X = _true_angle_minimum(i, j, v, C, X, unseen, free, a, system)
    return C + origin, X + origin
