"""Benchmark of the projective bundle adjustment on a Sphinx-sized synthetic scene.

    cd /work/main && OPENBLAS_NUM_THREADS=1 python tests/refine/bench_projective.py [--min-track 3] [--huber 1]
        [--outliers 0.02] [--layout ring] [--solver linea|scipy|pyceres] [--points 32668]

Sphinx.mat has 70 cameras, 32668 tracks and 148k observations (mean track
length 4.5, 39% two-view tracks). The synthetic scene matches those numbers:
each point is seen in a run of consecutive cameras with a geometric length
distribution. The start is the truth through a random projective transform,
with 1e-3 relative noise on the (image-normalised) cameras and DLT points.

Prints the time, the mean reprojection error before and after, and the
accuracy: the mean distance between the refined reprojections and the
noise-free projections, over all observations and over tracks seen >= 5 times
(the latter is dominated by the cameras).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from refine_scenes import sphinx_sized  # noqa: E402

from core.refine.projective import ProjectiveBAOptions, projective_bundle_adjust  # noqa: E402


def accuracy(scene, kept, tracks, P, Xh):
    xt = scene.project()[:, kept]
    x = np.einsum("kij,kj->ki", P[tracks.image], Xh[tracks.track])
    d = np.linalg.norm(x[:, :2] / x[:, 2:] - xt[tracks.image, tracks.track], axis=1)
    long = tracks.lengths[tracks.track] >= 5
    return float(np.nanmean(d)), float(np.nanmean(d[long]))


def add_outliers(tracks, fraction, rng):
    if fraction <= 0:
        return np.zeros(len(tracks.track), bool)
    k = int(round(fraction * len(tracks.track)))
    idx = rng.choice(len(tracks.track), size=k, replace=False)
    ang = rng.uniform(0, 2 * np.pi, k)
    r = rng.uniform(10, 100, k)
    tracks.xy[idx] += np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
    out = np.zeros(len(tracks.track), bool)
    out[idx] = True
    return out


def run_scipy(P0, X0, tracks, huber, min_track, tr_solver="lsmr", max_nfev=500):
    """scipy.optimize.least_squares(trf, huber, analytic sparse Jacobian) on the
    same normalised problem: 12 camera entries and 3 inhomogeneous point
    coordinates (the reference's parameterisation), image-normalised."""
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    from core.refine.projective import image_normalisation

    L = tracks.lengths
    keep = L[tracks.track] >= min_track
    img, trk, xy = tracks.image[keep], tracks.track[keep], tracks.xy[keep]
    u, pt = np.unique(trk, return_inverse=True)
    n, N, m = len(P0), len(u), len(img)
    T = image_normalisation(xy, img, n)
    Pn = T @ P0
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    X = X0[u]
    X = X[:, :3] / X[:, 3:]
    c = np.median(X, axis=0)
    s = np.median(np.linalg.norm(X - c, axis=1))
    D = np.eye(4)
    D[:3, :3] /= s
    D[:3, 3] = -c / s
    Pn = Pn @ np.linalg.inv(D)
    Xn = (X - c) / s
    xn = xy * T[img, 0, 0][:, None] + T[img, :2, 2]
    kpx = 1.0 / T[img, 0, 0]

    def unpack(z):
        return z[: 12 * n].reshape(n, 3, 4), z[12 * n:].reshape(N, 3)

    def fun(z):
        P, Xe = unpack(z)
        Xh = np.c_[Xe, np.ones(N)]
        x = np.einsum("kij,kj->ki", P[img], Xh[pt])
        return ((x[:, :2] / x[:, 2:] - xn) * kpx[:, None]).ravel()

    rows = np.repeat(np.arange(2 * m), 15)
    cols_c = 12 * img[:, None] + np.arange(12)[None]
    cols_p = 12 * n + 3 * pt[:, None] + np.arange(3)[None]
    cols = np.concatenate([cols_c, cols_p], axis=1)  # (m, 15)
    cols = np.repeat(cols[:, None, :], 2, axis=1).reshape(-1)

    def jac(z):
        P, Xe = unpack(z)
        Xh = np.c_[Xe, np.ones(N)]
        x = np.einsum("kij,kj->ki", P[img], Xh[pt])
        w = x[:, 2]
        uv = x[:, :2] / w[:, None]
        A = np.zeros((m, 2, 3))
        A[:, 0, 0] = A[:, 1, 1] = kpx / w
        A[:, :, 2] = -uv * (kpx / w)[:, None]
        Jc = (A[:, :, :, None] * Xh[pt][:, None, None, :]).reshape(m, 2, 12)
        Jp = np.einsum("kri,kij->krj", A, P[img][:, :, :3])
        vals = np.concatenate([Jc, Jp], axis=2).reshape(-1)
        return csr_matrix((vals, (rows, cols)), shape=(2 * m, 12 * n + 3 * N))

    z0 = np.concatenate([Pn.ravel(), Xn.ravel()])
    t = time.perf_counter()
    # x_scale="jac" stalled at the start (trust region collapsed); unit scaling is the better of the two
    jf = jac if tr_solver == "lsmr" else (lambda z: jac(z).toarray())
    # note: scipy's loss acts on each scalar residual, ours on the length of each 2-vector
    loss = "linear" if not np.isfinite(huber) else "huber"
    r = least_squares(fun, z0, jac=jf, method="trf", loss=loss, f_scale=huber if np.isfinite(huber) else 1.0,
                      tr_solver=tr_solver,
                      ftol=1e-10 if tr_solver == "exact" else 1e-6, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev, verbose=int(__import__("os").environ.get("LSQ_VERBOSE", "0")))
    secs = time.perf_counter() - t
    P, Xe = unpack(r.x)
    P_pix = np.linalg.inv(T) @ P @ D
    Xh = np.full((tracks.n_tracks, 4), np.nan)
    Xh[u] = np.c_[Xe * s + c, np.ones(N)]
    e = np.linalg.norm(r.fun.reshape(-1, 2), axis=1)
    return P_pix, Xh, secs, r.nfev, float(e.mean())


def run_pyceres(P0, X0, tracks, huber, min_track, threads=2):
    """pyceres (Ceres 2.x) with one Python cost function per observation: 12-entry
    cameras and 4-entry points, each on a sphere manifold, Huber loss, DENSE_SCHUR.
    Same image normalisation as the others."""
    import pyceres

    from core.refine.projective import image_normalisation

    L = tracks.lengths
    keep = L[tracks.track] >= min_track
    img, trk, xy = tracks.image[keep], tracks.track[keep], tracks.xy[keep]
    u, pt = np.unique(trk, return_inverse=True)
    n = len(P0)
    T = image_normalisation(xy, img, n)
    Pn = T @ P0
    Pn /= np.linalg.norm(Pn, axis=(1, 2), keepdims=True)
    Xn = X0[u] / np.linalg.norm(X0[u], axis=1, keepdims=True)
    xn = xy * T[img, 0, 0][:, None] + T[img, :2, 2]
    kpx = 1.0 / T[img, 0, 0]

    class Reprojection(pyceres.CostFunction):
        def __init__(self, obs, k):
            super().__init__()
            self.set_num_residuals(2)
            self.set_parameter_block_sizes([12, 4])
            self.obs, self.k = obs, k

        def Evaluate(self, parameters, residuals, jacobians):
            P = parameters[0].reshape(3, 4)
            X = parameters[1]
            x = P @ X
            uv = x[:2] / x[2]
            residuals[:] = (uv - self.obs) * self.k
            if jacobians is not None:
                A = np.array([[1.0, 0.0, -uv[0]], [0.0, 1.0, -uv[1]]]) * (self.k / x[2])
                if jacobians[0] is not None:
                    jacobians[0][:] = np.einsum("rk,l->rkl", A, X).ravel()
                if jacobians[1] is not None:
                    jacobians[1][:] = (A @ P).ravel()
            return True

    cams = [np.ascontiguousarray(Pn[i].ravel()) for i in range(n)]
    pts = [np.ascontiguousarray(Xn[j]) for j in range(len(u))]
    prob = pyceres.Problem()
    loss = pyceres.HuberLoss(huber)
    costs = []
    for k in range(len(img)):  # one residual block per observation: this is the measured cost
        c = Reprojection(xn[k], kpx[k])
        costs.append(c)
        prob.add_residual_block(c, loss, [cams[img[k]], pts[pt[k]]])
    for c in cams:
        prob.set_manifold(c, pyceres.SphereManifold(12))
    for x in pts:
        prob.set_manifold(x, pyceres.SphereManifold(4))
    opts = pyceres.SolverOptions()
    opts.linear_solver_type = pyceres.LinearSolverType.DENSE_SCHUR
    opts.function_tolerance = 1e-6
    opts.max_num_iterations = 100
    opts.num_threads = threads
    summary = pyceres.SolverSummary()
    t = time.perf_counter()
    pyceres.solve(opts, prob, summary)
    secs = time.perf_counter() - t
    P_pix = np.linalg.inv(T) @ np.array([c.reshape(3, 4) for c in cams])
    Xh = np.full((tracks.n_tracks, 4), np.nan)
    Xh[u] = np.array(pts)
    x = np.einsum("kij,kj->ki", P_pix[img], Xh[trk])
    e = np.linalg.norm(x[:, :2] / x[:, 2:] - xy, axis=1)
    return P_pix, Xh, secs, summary.num_successful_steps + summary.num_unsuccessful_steps, float(e.mean())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--min-track", type=int, default=ProjectiveBAOptions().min_track_length)
    ap.add_argument("--huber", type=float, default=ProjectiveBAOptions().huber_px)
    ap.add_argument("--outliers", type=float, default=0.0)
    ap.add_argument("--layout", default="ring")
    ap.add_argument("--points", type=int, default=32668)
    ap.add_argument("--cameras", type=int, default=70)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-graduated", action="store_true")
    ap.add_argument("--solver", default="linea", choices=["linea", "scipy", "pyceres"])
    a = ap.parse_args()
    t = time.perf_counter()
    scene, tracks, kept, P0, X0, H = sphinx_sized(seed=a.seed, layout=a.layout, n_cameras=a.cameras, n_points=a.points)
    rng = np.random.default_rng(a.seed + 99)
    outl = add_outliers(tracks, a.outliers, rng)
    print(f"scene: {scene.n_cameras} cameras, {tracks.n_tracks} tracks, {len(tracks.track)} observations "
          f"({outl.sum()} outliers), built in {time.perf_counter() - t:.1f} s")
    if a.solver in ("scipy", "pyceres"):
        run = run_scipy if a.solver == "scipy" else run_pyceres
        P, Xh, secs, it, err = run(P0, X0, tracks, a.huber, a.min_track)
        acc = accuracy(scene, kept, tracks, P, Xh)
        print(f"{a.solver}: {secs:.1f} s, {it} iterations/evaluations, mean error {err:.3f} px (one round), "
              f"accuracy (adjusted tracks) {acc[0]:.3f} / tracks >= 5 views {acc[1]:.3f} px")
        return
    o = ProjectiveBAOptions(min_track_length=a.min_track, huber_px=a.huber, rounds=a.rounds,
                            graduated=not a.no_graduated)
    r = projective_bundle_adjust(P0, X0, tracks, o)
    acc = accuracy(scene, kept, tracks, r.P, r.X_h)
    clean = ~outl
    print(f"linea LM-Schur: {r.seconds:.1f} s, {r.iterations} iterations, error before {r.mean_error_before:.2f} px, "
          f"after {r.mean_error_after:.3f} px, inliers {r.mean_error_inliers:.3f} px "
          f"({r.inliers.sum()} of {len(r.inliers)}; outliers caught {(~r.inliers & outl).sum()} of {outl.sum()})")
    x = np.einsum("kij,kj->ki", r.P[tracks.image], r.X_h[tracks.track])
    xt = scene.project()[:, kept][tracks.image, tracks.track]
    d = np.linalg.norm(x[:, :2] / x[:, 2:] - xt, axis=1)
    long = tracks.lengths[tracks.track] >= 5
    print(f"accuracy vs noise-free projections: all {np.mean(d[clean]):.3f} px, tracks >= 5 views "
          f"{np.mean(d[clean & long]):.3f} px; rounds {r.rounds}")


if __name__ == "__main__":
    main()
