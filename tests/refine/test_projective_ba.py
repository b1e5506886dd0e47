"""Projective bundle adjustment: exact recovery, noise, outliers, gauges, solver internals."""

from __future__ import annotations

import numpy as np
import pytest
from refine_scenes import projective_start, random_projective, sphinx_like_visibility, tracks_from_scene

from core.errors import Cancelled, InputError
from core.tracks import Tracks
from core.refine import projective as pr
from core.refine.projective import ProjectiveBAOptions, projective_bundle_adjust
from core.synthetic import SceneOptions, make_scene


def _problem(layout="ring", n=10, points=300, noise=0.0, seed=0, camera_noise=1e-3, sparse=False):
    """A scene and its projective start; sparse: Sphinx-like short tracks instead of full visibility."""
    rng = np.random.default_rng(seed)
    scene = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=points, seed=seed))
    vis = sphinx_like_visibility(scene, rng) if sparse else None
    tracks, kept = tracks_from_scene(scene, noise, rng, vis)
    P0, X0, H = projective_start(scene, tracks, rng, camera_noise)
    return scene, tracks, kept, P0, X0, rng


def _truth_error(scene, kept, tracks, P, Xh):
    """Distance of every observation's reprojection from the noise-free projection."""
    x = np.einsum("kij,kj->ki", P[tracks.image], Xh[tracks.track])
    xt = scene.project()[:, kept][tracks.image, tracks.track]
    return np.linalg.norm(x[:, :2] / x[:, 2:] - xt, axis=1)


def test_noise_free_recovery_is_exact():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0)
    r = projective_bundle_adjust(P0, X0, tracks)
    assert r.mean_error_before > 3.0  # a real start: pixels off
    assert r.mean_error_after < 1e-6
    assert np.max(_truth_error(scene, kept, tracks, r.P, r.X_h)) < 1e-5
    assert r.converged and r.inliers.all()


def test_noise_gives_the_noise_level_and_beats_the_measurements():
    scene, tracks, kept, P0, X0, _ = _problem(n=12, points=500, noise=1.0, seed=1)
    r = projective_bundle_adjust(P0, X0, tracks)
    # a Rayleigh(1) mean is 1.25; the fit absorbs part of it
    assert 0.8 < r.mean_error_after < 1.2
    d = _truth_error(scene, kept, tracks, r.P, r.X_h)
    assert np.mean(d) < 0.75  # closer to the truth than the measurements (1.25 on average)
    assert r.residuals.shape == (len(tracks.track), 2)


def test_gross_outliers_are_flagged_and_do_not_bias():
    scene, tracks, kept, P0, X0, rng = _problem(n=12, points=500, noise=0.5, seed=2)
    clean = projective_bundle_adjust(P0, X0, tracks)
    k = int(0.03 * len(tracks.track))
    idx = rng.choice(len(tracks.track), size=k, replace=False)
    xy = tracks.xy.copy()
    xy[idx] += rng.uniform(15, 80, size=(k, 2)) * rng.choice([-1, 1], size=(k, 2))
    dirty = Tracks(tracks.track, tracks.image, tracks.keypoint, xy, tracks.n_tracks)
    r = projective_bundle_adjust(P0, X0, dirty)
    assert np.count_nonzero(~r.inliers[idx]) >= 0.95 * k
    assert np.count_nonzero(~r.inliers) <= 1.3 * k
    assert r.mean_error_inliers < 0.7
    good = np.ones(len(xy), bool)
    good[idx] = False
    d_dirty = np.mean(_truth_error(scene, kept, tracks, r.P, r.X_h)[good])
    d_clean = np.mean(_truth_error(scene, kept, tracks, clean.P, clean.X_h)[good])
    assert d_dirty < 1.2 * d_clean


def test_least_squares_is_dragged_by_outliers_where_huber_is_not():
    scene, tracks, kept, P0, X0, rng = _problem(n=10, points=300, noise=0.5, seed=3)
    k = int(0.03 * len(tracks.track))
    idx = rng.choice(len(tracks.track), size=k, replace=False)
    xy = tracks.xy.copy()
    xy[idx] += 60.0
    dirty = Tracks(tracks.track, tracks.image, tracks.keypoint, xy, tracks.n_tracks)
    one = dict(rounds=1)
    ls = projective_bundle_adjust(P0, X0, dirty, ProjectiveBAOptions(huber_px=np.inf, **one))
    hu = projective_bundle_adjust(P0, X0, dirty, ProjectiveBAOptions(**one))
    good = np.ones(len(xy), bool)
    good[idx] = False
    e_ls = np.mean(_truth_error(scene, kept, tracks, ls.P, ls.X_h)[good])
    e_hu = np.mean(_truth_error(scene, kept, tracks, hu.P, hu.X_h)[good])
    assert e_hu < 0.5 * e_ls


def test_unregistered_cameras_are_left_out():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=4)
    P0 = P0.copy()
    P0[3] = np.nan
    r = projective_bundle_adjust(P0, X0, tracks)
    assert np.all(np.isnan(r.P[3]))
    on3 = tracks.image == 3
    assert np.all(np.isnan(r.residuals[on3])) and not np.any(r.inliers[on3])
    assert np.nanmax(np.linalg.norm(r.residuals[~on3], axis=1)) < 1e-5


def test_points_on_both_sides_of_the_plane_at_infinity():
    """A projective frame whose plane at infinity cuts through the scene: the
    homogeneous points must pass through infinity without trouble."""
    rng = np.random.default_rng(5)
    scene = make_scene(SceneOptions(layout="ring", n_cameras=8, n_points=250, seed=5))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    H = np.eye(4)
    H[3, :3] = [1.0 / 0.5, 0.0, 0.0]  # world plane x = -0.5 becomes the plane at infinity
    Xt = np.c_[scene.points[kept], np.ones(len(kept))]
    X = Xt @ np.linalg.inv(H).T
    assert (X[:, 3] > 0).any() and (X[:, 3] < 0).any()
    Pn, Xn, _ = projective_start(scene, tracks, rng, 1e-3, H=H)
    assert (Xn[:, 3] * Xn[:, :3].sum(axis=1) > 0).any() and (Xn[:, 3] * Xn[:, :3].sum(axis=1) < 0).any()
    r = projective_bundle_adjust(Pn, Xn, tracks)
    assert r.mean_error_before > 1.0
    assert r.mean_error_after < 1e-6
    assert r.X.shape == (len(kept), 4)


def test_inhomogeneous_points_in_and_out():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=6)
    X3 = X0[:, :3] / X0[:, 3:]
    r = projective_bundle_adjust(P0, X3, tracks)
    assert r.X.shape == (len(X3), 3)
    x = np.einsum("kij,kj->ki", r.P[tracks.image], np.c_[r.X, np.ones(len(r.X))][tracks.track])
    assert np.max(np.linalg.norm(x[:, :2] / x[:, 2:] - tracks.xy, axis=1)) < 1e-5


def test_short_tracks_are_retriangulated_not_adjusted():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.3, seed=7, points=1500, sparse=True)
    assert np.any(tracks.lengths == 2)
    r = projective_bundle_adjust(P0, X0, tracks, ProjectiveBAOptions(min_track_length=3))
    short = tracks.lengths[tracks.track] == 2
    assert not np.any(r.used[short]) and np.all(r.used[~short])
    assert not np.any(r.adjusted_tracks[tracks.lengths == 2])
    err = np.linalg.norm(r.residuals, axis=1)
    assert np.mean(err[short]) < 0.5  # two views fit nearly exactly once re-triangulated


def test_camera_scale_and_sign_follow_the_input():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=8)
    P0 = P0 * np.array([1, -3, 0.5, 2, 1, 1, -1, 7, 1, 1.0])[:, None, None]
    r = projective_bundle_adjust(P0, X0, tracks)
    np.testing.assert_allclose(np.linalg.norm(r.P, axis=(1, 2)), np.linalg.norm(P0, axis=(1, 2)), rtol=1e-12)
    assert np.all(np.sum(r.P * P0, axis=(1, 2)) > 0)


def test_cancel_raises():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=9)
    with pytest.raises(Cancelled):
        projective_bundle_adjust(P0, X0, tracks, cancel=lambda: True)


def test_bad_input():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=10)
    with pytest.raises(InputError):
        projective_bundle_adjust(P0[:, :, :3], X0, tracks)
    with pytest.raises(InputError):
        projective_bundle_adjust(P0, X0[:-1], tracks)
    P1 = np.full_like(P0, np.nan)
    P1[0] = P0[0]
    with pytest.raises(InputError):
        projective_bundle_adjust(P1, X0, tracks)


def test_progress_is_reported():
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=11)
    seen = []
    projective_bundle_adjust(P0, X0, tracks, progress=lambda f, msg: seen.append((f, msg)))
    assert seen and all(0 <= f <= 1 for f, _ in seen)


# ---------------------------------------------------------------------------
# internals: analytic Jacobians and the Schur solve


def _numeric_jacobian(evaluate, retract, state, n_c, pc, n_p, pp, eps=1e-7, n_g=0):
    base = evaluate(state).ravel()
    cols = []
    for kind, n, p in (("c", n_c, pc), ("p", n_p, pp), ("g", n_g, 1)):
        for i in range(n):
            for j in range(p):
                dc, dp = np.zeros((n_c, pc)), np.zeros((n_p, pp))
                dg = np.zeros(n_g) if n_g else None
                if kind == "c":
                    dc[i, j] = eps
                elif kind == "p":
                    dp[i, j] = eps
                else:
                    dg[i] = eps
                s = retract(state, dc, dp, dg) if n_g else retract(state, dc, dp)
                cols.append((evaluate(s).ravel() - base) / eps)
    return np.array(cols).T


def _dense_jacobian(Jc, Jp, cam, pt, n_c, n_p, Jg=None):
    m, _, pc = Jc.shape
    pp = Jp.shape[2]
    ng = 0 if Jg is None else Jg.shape[2]
    J = np.zeros((2 * m, n_c * pc + n_p * pp + ng))
    for k in range(m):
        J[2 * k:2 * k + 2, cam[k] * pc:(cam[k] + 1) * pc] = Jc[k]
        J[2 * k:2 * k + 2, n_c * pc + pt[k] * pp:n_c * pc + (pt[k] + 1) * pp] = Jp[k]
        if ng:
            J[2 * k:2 * k + 2, n_c * pc + n_p * pp:] = Jg[k]
    return J


def test_projective_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    n_c, n_p = 3, 4
    P = rng.normal(size=(n_c, 3, 4))
    P /= np.linalg.norm(P, axis=(1, 2), keepdims=True)
    X = rng.normal(size=(n_p, 4))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    cam, pt = np.repeat(np.arange(n_c), n_p), np.tile(np.arange(n_p), n_c)
    model = pr._ProjectiveModel(cam, pt, rng.normal(size=(len(cam), 2)), rng.uniform(0.5, 2.0, len(cam)))
    model.set_bases((P, X))
    e, Jc, Jp = model.linearise((P, X))
    Jn = _numeric_jacobian(model.evaluate, model.retract, (P, X), n_c, 11, n_p, 3)
    Ja = _dense_jacobian(Jc, Jp, cam, pt, n_c, n_p)
    np.testing.assert_allclose(Ja, Jn, atol=1e-5 * np.abs(Ja).max())


@pytest.mark.parametrize("sparse", [False, True])
def test_schur_step_equals_the_dense_damped_solve(sparse, monkeypatch):
    """Both reduced-system solvers, the sparse one (large scenes) with the shared parameters too."""
    if sparse:
        monkeypatch.setattr(pr, "DENSE_LIMIT", 0)
    rng = np.random.default_rng(1)
    n_c, n_p, pc, pp, ng = 4, 6, 5, 3, 2
    cam = np.repeat(np.arange(n_c), n_p)
    pt = np.tile(np.arange(n_p), n_c)
    keep = rng.random(len(cam)) < 0.8
    keep[:n_p] = True  # every point seen at least once
    cam, pt = cam[keep], pt[keep]
    m = len(cam)
    Jc, Jp, Jg = rng.normal(size=(m, 2, pc)), rng.normal(size=(m, 2, pp)), rng.normal(size=(m, 2, ng))
    e = rng.normal(size=(m, 2))
    st = pr._Structure(cam, pt, n_c, n_p)
    U = st.per_camera(Jc, Jc)
    gc = st.per_camera(Jc, e)
    V = pr._block_sums(st.by_pt, np.matmul(np.swapaxes(Jp, 1, 2), Jp))
    gp = pr._block_sums(st.by_pt, np.matmul(np.swapaxes(Jp, 1, 2), e[:, :, None])[:, :, 0])
    WoT = np.matmul(np.swapaxes(Jp, 1, 2), Jc)
    g2 = Jg.reshape(-1, ng)
    glob = {"U": g2.T @ g2, "Ucg": st.per_camera(Jc, Jg), "g": g2.T @ e.ravel(),
            "W": pr._block_sums(st.by_pt, np.matmul(np.swapaxes(Jp, 1, 2), Jg)), "D": np.diag(g2.T @ g2).copy()}
    Dc = np.diagonal(U, axis1=1, axis2=2).copy()
    Dp = np.diagonal(V, axis1=1, axis2=2).copy()
    lam = 0.3
    dc, dp, dg = pr._solve_damped(st, U, V, WoT, gc, gp, Dc, Dp, lam, glob)
    J = _dense_jacobian(Jc, Jp, cam, pt, n_c, n_p, Jg)
    A = J.T @ J
    A += lam * np.diag(np.concatenate([Dc.ravel(), Dp.ravel(), glob["D"]]))
    x = np.linalg.solve(A, -J.T @ e.ravel())
    np.testing.assert_allclose(np.concatenate([dc.ravel(), dp.ravel(), dg]), x, rtol=1e-9, atol=1e-12)


def test_matches_scipy_least_squares_optimum():
    """The same optimum as scipy's trust-region reflective solver with an exact
    (dense) trust-region step and the reference's 12 + 3 parameterisation: an
    independent solver and Jacobian. Least squares, because scipy's Huber acts
    on each scalar residual and ours on each 2-vector."""
    from bench_projective import run_scipy

    scene, tracks, kept, P0, X0, _ = _problem(n=6, points=60, noise=0.5, seed=12, camera_noise=3e-4)
    opts = ProjectiveBAOptions(rounds=1, min_track_length=2, huber_px=np.inf, function_tolerance=1e-12)
    r = projective_bundle_adjust(P0, X0, tracks, opts)
    P_s, X_s, _secs, _nfev, _err = run_scipy(P0, X0, tracks, np.inf, 2, tr_solver="exact", max_nfev=200)
    x = np.einsum("kij,kj->ki", P_s[tracks.image], X_s[tracks.track])
    e_s = x[:, :2] / x[:, 2:] - tracks.xy
    c_ours = pr.robust_cost(r.residuals, np.inf)
    c_scipy = pr.robust_cost(e_s, np.inf)
    assert r.mean_error_before > 1.0
    assert abs(c_ours - c_scipy) <= 1e-6 * c_scipy


def test_random_projective_is_conditioned():
    H = random_projective(np.random.default_rng(0))
    assert np.linalg.cond(H) < 20


def test_sparse_reduced_system_gives_the_dense_result(monkeypatch):
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.5, seed=13, points=200)
    dense = projective_bundle_adjust(P0, X0, tracks, ProjectiveBAOptions(rounds=1))
    monkeypatch.setattr(pr, "DENSE_LIMIT", 10)
    sparse = projective_bundle_adjust(P0, X0, tracks, ProjectiveBAOptions(rounds=1))
    assert sparse.iterations == dense.iterations
    np.testing.assert_allclose(sparse.residuals, dense.residuals, atol=1e-6)


def test_long_tracks_solved_jointly_on_fewer_views_still_reach_the_truth(monkeypatch):
    """Past MAX_OBSERVATION_PAIRS the joint solve keeps fewer views of each track, then the points are refined
    on all: noise-free, back to the truth on every observation."""
    scene, tracks, kept, P0, X0, _ = _problem(noise=0.0, seed=13, points=200)
    L = tracks.lengths
    monkeypatch.setattr(pr, "MAX_OBSERVATION_PAIRS", int((L * (L - 1) // 2).sum()) // 3)
    r = projective_bundle_adjust(P0, X0, tracks, ProjectiveBAOptions(rounds=1, function_tolerance=1e-14))
    assert r.rounds[0]["joint_observations"] < r.rounds[0]["observations"] == len(tracks.track)
    assert r.mean_error_before > 1.0
    assert np.nanmax(np.linalg.norm(r.residuals, axis=1)) < 1e-6
