"""Metric upgrade by self-calibration: exact recovery, noise, mirror, per-image focal, KITTI."""

from __future__ import annotations

import numpy as np
import pytest
from refine_scenes import projective_start, random_projective, tracks_from_scene

from core.errors import Cancelled, ReconstructionError
from core.geometry import project_to_so3, projection_from_pose, rotation_angle_deg
from core.refine.projective import projective_bundle_adjust
from core.refine.selfcalib import (SelfCalibOptions, decompose, euclidean_adjust, intrinsics_from_omega,
                                   metric_upgrade)
from core.synthetic import KITTI_K, SceneOptions, make_scene


def _projective(scene, kept, H):
    P = scene.P @ H
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    X = np.c_[scene.points[kept], np.ones(len(kept))] @ np.linalg.inv(H).T
    return P, X


def _canonical(R, C):
    """Truth in the upgrade's frame: camera 0 at the origin with R = I, unit median distance."""
    s = np.median(np.linalg.norm(C[1:] - C[0], axis=1))
    return R @ R[0].T, (C - C[0]) @ R[0].T / s, s


def _same_up_to_scale(A, B):
    """Largest relative difference between matrices A_i and B_i, each up to scale and sign."""
    a = A / np.linalg.norm(A, axis=(1, 2), keepdims=True)
    b = B / np.linalg.norm(B, axis=(1, 2), keepdims=True)
    s = np.sign(np.sum(a * b, axis=(1, 2)))
    return float(np.max(np.linalg.norm(a - s[:, None, None] * b, axis=(1, 2))))


def _depths(up, tracks):
    X = up.points[tracks.track]
    return np.einsum("kj,kj->k", up.R[tracks.image, 2], X - up.C[tracks.image])


@pytest.mark.parametrize("layout", ["ring", "random"])
def test_noise_free_upgrade_is_exact(layout):
    rng = np.random.default_rng(1)
    scene = make_scene(SceneOptions(layout=layout, n_cameras=8, n_points=200, seed=1))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    H = random_projective(rng)
    P, X = _projective(scene, kept, H)
    up = metric_upgrade(P, scene.sizes, X, tracks, SelfCalibOptions(focal_search="never"))
    assert np.max(np.abs(up.focal / scene.K[:, 0, 0] - 1)) < 1e-7
    np.testing.assert_allclose(up.K, scene.K, atol=1e-5)
    np.testing.assert_allclose(up.K_pinhole, scene.K, atol=1e-5)  # the synthetic principal point is the centre
    # P_i H ~ K_i R_i [I | -C_i], and points = H^-1 X
    assert _same_up_to_scale(P @ up.H, projection_from_pose(up.K, up.R, up.C)) < 1e-9
    Xm = X @ np.linalg.inv(up.H).T
    np.testing.assert_allclose(Xm[:, :3] / Xm[:, 3:], up.points, atol=1e-9)
    # the truth up to a similarity, in the documented canonical frame
    Rt, Ct, s = _canonical(scene.R, scene.C)
    assert np.max(rotation_angle_deg(up.R @ np.swapaxes(Rt, 1, 2))) < 1e-5
    np.testing.assert_allclose(up.C, Ct, atol=1e-7)
    pts = (scene.points[kept] - scene.C[0]) @ scene.R[0].T / s
    np.testing.assert_allclose(up.points, pts, atol=1e-6)
    assert np.all(_depths(up, tracks) > 0) and up.info["cheirality"] == 1.0
    assert not up.info["refined"] and not up.info["near_critical"]
    # the default ends with the Euclidean adjustment, which stays exact
    ref = metric_upgrade(P, scene.sizes, X, tracks)
    assert ref.info["refined"] and not ref.info["focal_grid_search"]
    assert np.max(np.abs(ref.focal / scene.K[:, 0, 0] - 1)) < 1e-7
    np.testing.assert_allclose(ref.K_pinhole, scene.K, atol=1e-4)
    np.testing.assert_allclose(ref.C, Ct, atol=1e-7)
    np.testing.assert_allclose(ref.points, pts, atol=1e-6)
    assert ref.info["H_fit"] < 1e-9


@pytest.mark.parametrize("views", ["all", "fewer"])
def test_the_sparse_solver_frees_the_shared_focal_length_too(views, monkeypatch):
    """Past DENSE_LIMIT (about 1000 cameras for the Euclidean step) the reduced system is sparse; the
    final adjustment, which frees the shared focal length, must run there and stay exact, also when
    long tracks (past MAX_OBSERVATION_PAIRS) leave it fewer views of each."""
    import core.refine.projective as pr

    monkeypatch.setattr(pr, "DENSE_LIMIT", 0)
    if views == "fewer":
        monkeypatch.setattr(pr, "MAX_OBSERVATION_PAIRS", 2000)  # tracks of 8 views: 5600 pairs
    rng = np.random.default_rng(1)
    scene = make_scene(SceneOptions(layout="random", n_cameras=8, n_points=200, seed=1))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    P, X = _projective(scene, kept, random_projective(rng))
    P[:, :, 3] += 1e-4 * rng.normal(size=(8, 3))  # a start off the optimum: the adjustment must take steps
    up = metric_upgrade(P, scene.sizes, X, tracks)
    assert up.info["refined"]
    assert np.max(np.abs(up.focal / scene.K[:, 0, 0] - 1)) < 1e-6


def test_reflections_are_resolved_by_cheirality():
    """det H < 0 (a mirror) and a point reflection through the origin: the
    upgrade must still put every point in front of every camera."""
    rng = np.random.default_rng(2)
    scene = make_scene(SceneOptions(layout="random", n_cameras=7, n_points=150, seed=2))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    for D in (np.diag([-1.0, 1, 1, 1]), np.diag([1.0, 1, 1, -1]), np.diag([1.0, -1, 1, -1])):
        H = random_projective(rng) @ D
        P, X = _projective(scene, kept, H)
        P = P * rng.choice([-1.0, 1.0], size=len(P))[:, None, None]  # arbitrary camera signs
        up = metric_upgrade(P, scene.sizes, X, tracks)
        assert np.all(_depths(up, tracks) > 0)
        assert np.all(np.linalg.det(up.R) > 0.999999)
        assert np.max(np.abs(up.focal / 800.0 - 1)) < 1e-7


def test_an_algebraic_focal_outside_the_range_goes_to_the_grid(monkeypatch):
    """General motion, so not near-critical; the algebraic focal length forced to 14 times the truth (as KITTI
    every fifth frame gave 0.3 and 59 px) is no start: the grid search finds the focal length."""
    import core.refine.selfcalib as sc

    rng = np.random.default_rng(1)
    scene = make_scene(SceneOptions(layout="random", n_cameras=8, n_points=200, seed=1))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    P, X = _projective(scene, kept, random_projective(rng))
    solve = sc._solve_pf
    monkeypatch.setattr(sc, "_solve_pf", lambda *a: (lambda p, f, cost: (p, 14.0 * f, cost))(*solve(*a)))
    up = metric_upgrade(P, scene.sizes, X, tracks)
    assert not up.info["algebraic_focal_in_range"] and not up.info["near_critical"]
    assert "focal_profile" in up.info
    assert np.max(np.abs(up.focal / 800.0 - 1)) < 1e-6


@pytest.mark.parametrize("layout,seed", [("ring", 3), ("random", 4), ("random", 5)])
def test_noisy_focal_within_one_percent(layout, seed):
    """1 px noise, through the projective bundle adjustment, as in the pipeline."""
    rng = np.random.default_rng(seed)
    scene = make_scene(SceneOptions(layout=layout, n_cameras=10, n_points=400, seed=seed))
    tracks, kept = tracks_from_scene(scene, 1.0, rng)
    P0, X0, _ = projective_start(scene, tracks, rng, 1e-4)
    ba = projective_bundle_adjust(P0, X0, tracks)
    up = metric_upgrade(ba.P, scene.sizes, ba.X_h, tracks)
    assert abs(up.focal[0] / 800.0 - 1) < 0.01
    Rt, Ct, _ = _canonical(scene.R, scene.C)
    assert np.max(rotation_angle_deg(up.R @ np.swapaxes(Rt, 1, 2))) < 1.0
    assert np.mean(_depths(up, tracks) > 0) > 0.99


def test_per_image_focal_lengths():
    rng = np.random.default_rng(6)
    scene = make_scene(SceneOptions(layout="random", n_cameras=8, n_points=200, seed=6))
    f = np.array([600.0, 700, 800, 900, 1000, 650, 750, 850])
    scene.K[:, 0, 0] = scene.K[:, 1, 1] = f
    tracks, kept = tracks_from_scene(scene, 0.0, rng, np.ones_like(scene.visible))
    P, X = _projective(scene, kept, random_projective(rng))
    per = metric_upgrade(P, scene.sizes, X, tracks, SelfCalibOptions(shared_focal=False))
    assert np.max(np.abs(per.focal / f - 1)) < 1e-6
    shared = metric_upgrade(P, scene.sizes, X, tracks, SelfCalibOptions(focal_search="never"))
    assert shared.info["shared_focal"]  # same image sizes: shared by default
    assert np.max(np.abs(shared.focal / f - 1)) > 0.05  # and wrong for a zooming camera


def test_mixed_image_sizes_default_to_per_image_focal():
    rng = np.random.default_rng(7)
    scene = make_scene(SceneOptions(layout="ring", n_cameras=6, n_points=150, seed=7))
    sizes = scene.sizes.copy()
    sizes[2] = [1000.0, 760.0]
    scene.K[2, :2, 2] = sizes[2] / 2  # a different camera, principal point at its centre
    tracks, kept = tracks_from_scene(scene, 0.0, rng, np.ones_like(scene.visible))
    P, X = _projective(scene, kept, random_projective(rng))
    up = metric_upgrade(P, sizes, X, tracks)
    assert not up.info["shared_focal"]
    assert np.max(np.abs(up.focal / 800.0 - 1)) < 1e-6


def test_unregistered_cameras_and_no_points():
    rng = np.random.default_rng(8)
    scene = make_scene(SceneOptions(layout="ring", n_cameras=7, n_points=150, seed=8))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    P, X = _projective(scene, kept, random_projective(rng))
    P[4] = np.nan
    up = metric_upgrade(P, scene.sizes)
    assert not up.registered[4] and np.all(np.isnan(up.K[4])) and np.isnan(up.focal[4])
    ok = up.registered
    assert np.max(np.abs(up.focal[ok] / 800.0 - 1)) < 1e-7
    assert up.points.shape == (0, 3) and np.isnan(up.info["cheirality"])
    with pytest.raises(ReconstructionError):
        metric_upgrade(P[:2], scene.sizes[:2])
    with pytest.raises(Cancelled):
        metric_upgrade(P, scene.sizes, cancel=lambda: True)


def test_intrinsics_and_decomposition_are_exact():
    rng = np.random.default_rng(9)
    n = 20
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = rng.uniform(300, 2000, n)
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.9, 1.1, n)
    K[:, 0, 1] = rng.normal(scale=5, size=n)
    K[:, :2, 2] = rng.uniform(100, 900, (n, 2))
    K[:, 2, 2] = 1
    R = project_to_so3(rng.normal(size=(n, 3, 3)))
    C = rng.normal(size=(n, 3))
    P = projection_from_pose(K, R, C) * rng.uniform(-3, 3, n)[:, None, None]
    K2, R2, C2, ok = decompose(P)
    assert ok.all()
    np.testing.assert_allclose(K2, K, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(C2, C, atol=1e-10)
    # R is fixed up to the sign of the camera: R2 = +-R
    assert np.max(np.minimum(np.abs(R2 - R).max(axis=(1, 2)), np.abs(R2 + R).max(axis=(1, 2)))) < 1e-10
    fx, fy, s, u, v, ok = intrinsics_from_omega(K @ np.swapaxes(K, 1, 2) * 7.0)
    np.testing.assert_allclose(np.c_[fx, fy, s, u, v], np.c_[K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], K[:, 0, 2], K[:, 1, 2]],
                               rtol=1e-10)


def test_a_camera_without_a_finite_centre_is_flagged_not_raised():
    """A plane at infinity through a camera's centre (a bad upgrade start) makes its left 3x3 singular:
    that camera is not ok, the others decompose as before (this raised in the SVD)."""
    rng = np.random.default_rng(3)
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R = project_to_so3(rng.normal(size=(3, 3, 3)))
    P = projection_from_pose(np.repeat(K[None], 3, 0), R, rng.normal(size=(3, 3)))
    P[1, :, :3] = np.outer(P[1, :, 0], [1.0, 2.0, 0.5])  # rank one: no finite centre
    K2, R2, C2, ok = decompose(P)
    assert ok.tolist() == [True, False, True]
    assert np.isnan(R2[1]).all() and np.isnan(C2[1]).all()
    np.testing.assert_allclose(K2[[0, 2]], np.repeat(K[None], 2, 0), rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("search", ["never", "always"])
def test_a_camera_the_upgrade_cannot_place_is_left_out_and_the_rest_stay_exact(search):
    """A camera no plane at infinity gives a pose (a rank-2 P): it is unregistered and counted, the others are
    upgraded exactly. Such cameras used to make every start fail, and with it the whole model."""
    rng = np.random.default_rng(1)
    scene = make_scene(SceneOptions(layout="random", n_cameras=9, n_points=200, seed=1))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    P, X = _projective(scene, kept, random_projective(rng))
    P[4, 2] = 0.0
    up = metric_upgrade(P, scene.sizes, X, tracks, SelfCalibOptions(focal_search=search))
    assert up.registered.tolist() == [True] * 4 + [False] + [True] * 4 and up.info["unplaced"] == 1
    good = up.registered
    assert np.max(np.abs(up.focal[good] / scene.K[good, 0, 0] - 1)) < 1e-6
    assert np.isnan(up.R[4]).all()


def test_euclidean_jacobian_matches_finite_differences():
    from test_projective_ba import _dense_jacobian, _numeric_jacobian

    from core.refine.selfcalib import _EuclideanModel

    rng = np.random.default_rng(10)
    n_c, n_p = 3, 4
    R = project_to_so3(rng.normal(size=(n_c, 3, 3)))
    C = rng.normal(size=(n_c, 3))
    X = np.c_[rng.normal(size=(n_p, 3)) * 0.3 + [0, 0, 6], np.ones(n_p)]
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    R = R @ np.eye(3)
    cam, pt = np.repeat(np.arange(n_c), n_p), np.tile(np.arange(n_p), n_c)
    model = _EuclideanModel(np.array([[1000.0, 700.0]] * n_c), cam, pt, rng.normal(size=(len(cam), 2)), free=(0, 1, 2))
    state = (R, C, X, np.array([0.8, 0.01, -0.02]))
    e, Jc, Jp, Jg = model.linearise(state)
    Jn = _numeric_jacobian(model.evaluate, model.retract, state, n_c, 6, n_p, 3, eps=1e-7, n_g=3)
    Ja = _dense_jacobian(Jc, Jp, cam, pt, n_c, n_p, Jg)
    np.testing.assert_allclose(Ja, Jn, atol=2e-5 * np.abs(Ja).max())


def test_euclidean_adjustment_recovers_perturbed_poses():
    rng = np.random.default_rng(11)
    scene = make_scene(SceneOptions(layout="random", n_cameras=6, n_points=150, seed=11))
    tracks, kept = tracks_from_scene(scene, 0.0, rng)
    R0 = project_to_so3(scene.R + 0.01 * rng.normal(size=scene.R.shape))
    C0 = scene.C + 0.02 * rng.normal(size=scene.C.shape)
    X0 = np.c_[scene.points[kept] + 0.02 * rng.normal(size=(len(kept), 3)), np.ones(len(kept))]
    R, C, X, theta, cost, rep = euclidean_adjust(scene.sizes, (800.0 / 1024, 0.0, 0.0), R0, C0, X0,
                                                 tracks.image, tracks.track, tracks.xy, free=(0, 1, 2))
    assert cost < 1e-12 and rep.cost_initial > 10.0
    np.testing.assert_allclose(theta, [800.0 / 1024, 0.0, 0.0], atol=1e-8)


# ---------------------------------------------------------------------------
# near-critical street sequences (KITTI trajectory 06, focal 707.09 px, 1226 x 370)


def _kitti(step, noise, points, seed):
    rng = np.random.default_rng(seed)
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=10, n_points=points, seed=seed,
                                    kitti_sequence="06", kitti_step=step))
    tracks, kept = tracks_from_scene(scene, noise, rng)
    if noise == 0:
        P, X = _projective(scene, kept, random_projective(rng))
        return scene, tracks, P, X
    P0, X0, _ = projective_start(scene, tracks, rng, 1e-4)
    ba = projective_bundle_adjust(P0, X0, tracks)
    return scene, tracks, ba.P, ba.X_h


def test_kitti_noise_free_needs_the_focal_search():
    """Forward motion with 1.3 degrees of rotation: the constraints alone miss
    the focal length (the principal point prior is 11 px off), the Euclidean
    focal search finds it."""
    scene, tracks, P, X = _kitti(step=5, noise=0.0, points=600, seed=0)
    alg = metric_upgrade(P, scene.sizes, X, tracks, SelfCalibOptions(focal_search="never"))
    up = metric_upgrade(P, scene.sizes, X, tracks)
    assert up.info["max_rotation_deg"] < 3.0 and up.info["refined"]
    f = KITTI_K[0, 0]
    assert abs(up.focal[0] / f - 1) < 0.01
    assert abs(up.focal[0] / f - 1) < abs(alg.focal[0] / f - 1)
    assert np.mean(_depths(up, tracks) > 0) > 0.999
    assert up.info["H_fit"] < 1e-3  # H still relates the projective and metric frames
    np.testing.assert_allclose(up.K_pinhole, up.K, atol=1e-9)  # the adjustment's intrinsics are pinhole
    # the principal point moves from the centre towards the truth (11 px away), held back by its prior
    d_est = np.linalg.norm(up.K_pinhole[0, :2, 2] - KITTI_K[:2, 2])
    assert d_est < 0.8 * np.linalg.norm(scene.sizes[0] / 2 - KITTI_K[:2, 2])


def test_kitti_noisy_focal_within_five_percent():
    """0.5 px noise, through the projective bundle adjustment: frames 0-45 step 5
    of the sequence 06 trajectory (1.3 degrees of rotation over 54 m)."""
    scene, tracks, P, X = _kitti(step=5, noise=0.5, points=1500, seed=1)
    up = metric_upgrade(P, scene.sizes, X, tracks)
    err = abs(up.focal[0] / KITTI_K[0, 0] - 1)
    assert err < 0.05
    assert up.info["focal_std_rel"] < 0.05 and err < 3 * up.info["focal_std_rel"]  # an honest error bar


def test_kitti_consecutive_frames_are_flagged_as_undetermined():
    """Frames 0-9 of the same trajectory rotate 0.5 degrees in all: with 0.5 px
    noise the images do not fix the focal length, and the result says so."""
    scene, tracks, P, X = _kitti(step=1, noise=0.5, points=800, seed=2)
    up = metric_upgrade(P, scene.sizes, X, tracks)
    assert up.info["refined"] and up.info["max_rotation_deg"] < 1.0
    assert up.info["focal_std_rel"] > 0.1 or up.info["focal_at_bound"]
