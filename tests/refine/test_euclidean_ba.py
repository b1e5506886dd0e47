"""Euclidean BA (pycolmap/Ceres): perturbed synthetic scenes converge back, focal included, and it can be cancelled."""

import time
from dataclasses import replace

import numpy as np
import pytest

from core.errors import Cancelled
from core.evaluate import pose_errors
from core.geometry import projection_from_pose, rotation_about
from core.tracks import Tracks
from core.model import Model
from core.refine.euclidean import bundle_adjust, joint_views_per_track
from core.synthetic import SceneOptions, make_scene


def _model(n=8, n_points=1500, seed=0, outliers=0.0):
    sc = make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=n_points, seed=seed))
    x, vis = sc.project(), sc.visible
    keep = vis.sum(axis=0) >= 2
    vis, x, pts = vis[:, keep], x[:, keep], sc.points[keep]
    track, image = np.nonzero(vis.T)
    xy = x[image, track].copy()
    rng = np.random.default_rng(seed)
    bad = rng.random(len(xy)) < outliers
    xy[bad] += rng.uniform(-40, 40, size=(int(bad.sum()), 2))
    t = Tracks(track, image, np.zeros(len(track), int), xy, vis.shape[1])
    m = Model([f"{i}.png" for i in range(n)], sc.sizes, np.ones(n, bool), projection_from_pose(sc.K, sc.R, sc.C),
              pts, t, K=sc.K.copy(), R=sc.R.copy(), C=sc.C.copy(), metric=True)
    return m, bad


def _perturb(m, seed=1, rot_deg=0.3, shift=0.05, point_noise=0.1, focal=1.0):
    rng = np.random.default_rng(seed)
    R = rotation_about(rng.normal(size=(m.n_images, 3)), np.radians(rot_deg)) @ m.R
    C = m.C + rng.normal(scale=shift, size=m.C.shape)
    K = m.K.copy()
    K[:, :2, :2] *= focal
    return replace(m, K=K, R=R, C=C, points=m.points + rng.normal(scale=point_noise, size=m.points.shape),
                   P=projection_from_pose(K, R, C))


def test_perturbed_scene_converges_to_zero_reprojection_error():
    m, _ = _model()
    p = _perturb(m)
    assert p.mean_reprojection_error() > 3.0
    out = bundle_adjust(p)
    assert out.mean_reprojection_error() < 1e-4
    assert out.info["bundle_adjustment"]["mean_reprojection_error_px_before"] > 3.0
    np.testing.assert_allclose(out.K, p.K)  # focal not refined unless asked
    np.testing.assert_allclose(out.P[2], projection_from_pose(out.K[2], out.R[2], out.C[2]))


def test_the_views_cap_bounds_the_coupling_and_leaves_short_tracks_whole():
    assert joint_views_per_track(np.array([2, 5, 40, 50])) is None
    lengths = np.r_[np.full(1000, 10), np.full(10, 500)]
    cap = joint_views_per_track(lengths, max_coupling=50)
    coupling = lambda c: (np.minimum(lengths, c) ** 2).sum() / np.minimum(lengths, c).sum()  # noqa: E731
    assert coupling(cap) <= 50 < coupling(cap + 1)


def test_long_tracks_solved_on_fewer_views_still_converge_and_keep_every_observation():
    """A joint solve on a few views per track (forced by a low coupling bound), then the points on all views:
    noise-free, back to the truth; every observation still in the model, every point fit to all of them."""
    m, _ = _model(n=12, n_points=2000, seed=4)
    p = _perturb(m, seed=2, rot_deg=0.1, shift=0.02)
    assert np.median(m.tracks.lengths) > 4
    out = bundle_adjust(p, max_coupling=4.0)
    assert out.info["bundle_adjustment"]["joint_views_per_track"] is not None
    assert len(out.tracks.track) == len(m.tracks.track)
    assert out.mean_reprojection_error() < 1e-4
    assert pose_errors(out.R, out.C, out.registered, m.R, m.C).mean_position < 1e-5 * np.ptp(m.C, axis=0).max()
    whole = bundle_adjust(p)
    assert whole.info["bundle_adjustment"]["joint_views_per_track"] is None


def test_the_points_refined_in_parts_end_where_they_end_refined_at_once(monkeypatch):
    """With the cameras held every point is its own problem: solved a few hundred observations at a time, the
    points and cameras come out as from one solve (noisy data, so both end at a real minimum, not zero)."""
    import core.refine.euclidean as eu

    m, _ = _model(n=12, n_points=2000, seed=4)
    rng = np.random.default_rng(5)
    m = replace(m, tracks=replace(m.tracks, xy=m.tracks.xy + rng.normal(0, 0.5, m.tracks.xy.shape)))
    p = _perturb(m, seed=2, rot_deg=0.1, shift=0.02)
    solves = []
    solve = eu._solve
    monkeypatch.setattr(eu, "_solve", lambda rec, *a: (solves.append(rec.num_points3D()), solve(rec, *a)))
    once = bundle_adjust(p, max_coupling=4.0)
    assert len(solves) == 2  # the joint solve, then the points in one piece
    monkeypatch.setattr(eu, "POINTS_PER_SOLVE_OBSERVATIONS", 300)
    parts = bundle_adjust(p, max_coupling=4.0)
    assert len(solves) - 3 >= 10 and sum(solves[3:]) == solves[1]  # ten parts or more, every point in one
    np.testing.assert_array_equal(parts.C, once.C)  # the joint solve is the same; the points alone differ
    scale = np.ptp(m.points, axis=0).max()
    assert np.max(np.linalg.norm(parts.points - once.points, axis=1)) < 1e-6 * scale
    assert abs(parts.mean_reprojection_error() - once.mean_reprojection_error()) < 1e-6


def test_shared_focal_is_refined_for_self_calibration():
    m, _ = _model(seed=2)
    p = _perturb(m, seed=3, focal=1.03)
    out = bundle_adjust(p, refine_focal=True)
    assert out.mean_reprojection_error() < 1e-3
    assert np.ptp(out.K[:, 0, 0]) == 0.0  # one focal length for all images
    assert out.K[0, 0, 0] == pytest.approx(m.K[0, 0, 0], rel=0.01)


def test_a_focal_length_in_a_flat_valley_is_converged(monkeypatch):
    """Five frames of forward motion with 1 px noise fix f only weakly: the cost falls by little per
    iteration long before f has converged. Refining it must end where a far tighter stop ends, not
    where Ceres's default function tolerance (1e-6) leaves it (823 against 884 px here)."""
    import core.refine.euclidean as euclidean

    m, _ = _model(n=5, n_points=1500, seed=2)
    noisy = replace(m.tracks, xy=m.tracks.xy + np.random.default_rng(2).normal(scale=1.0, size=m.tracks.xy.shape))
    start = _perturb(replace(m, tracks=noisy), seed=12, focal=1.05, point_noise=0.05)
    f = bundle_adjust(start, refine_focal=True).K[0, 0, 0]
    monkeypatch.setattr(euclidean, "FUNCTION_TOLERANCE_INTRINSICS", 1e-12)
    converged = bundle_adjust(start, refine_focal=True).K[0, 0, 0]
    monkeypatch.setattr(euclidean, "FUNCTION_TOLERANCE_INTRINSICS", euclidean.FUNCTION_TOLERANCE)
    early = bundle_adjust(start, refine_focal=True).K[0, 0, 0]
    assert f == pytest.approx(converged, rel=1e-3)
    assert abs(early / converged - 1) > 0.02  # the case is a real one: the default stop would be far off


def test_robust_loss_ignores_outlier_observations():
    m, bad = _model(seed=4, outliers=0.05)
    out = bundle_adjust(_perturb(m, seed=5), loss="cauchy", loss_scale_px=1.0)
    e = out.reprojection_errors()
    assert np.median(e[~bad]) < 0.05


def test_cancel_stops_ceres():
    m, _ = _model(n=20, n_points=8000, seed=6)
    p = _perturb(m, seed=7, point_noise=0.3)
    start = time.perf_counter()
    with pytest.raises(Cancelled):
        bundle_adjust(p, cancel=lambda: time.perf_counter() - start > 0.3, max_iterations=1000)
    assert time.perf_counter() - start < 5.0


def test_ctrl_c_stops_ceres_at_once():
    """Ceres runs on a worker thread, so Ctrl-C (KeyboardInterrupt in the main thread) is not held back by C++."""
    import _thread
    import signal
    import threading

    m, _ = _model(n=20, n_points=8000, seed=6)
    p = _perturb(m, seed=7, point_noise=0.3)
    saved = signal.signal(signal.SIGINT, signal.default_int_handler)  # ignored when run in the background
    threading.Timer(0.3, _thread.interrupt_main).start()
    start = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            bundle_adjust(p, max_iterations=1000)
    finally:
        signal.signal(signal.SIGINT, saved)
    assert time.perf_counter() - start < 3.0
    assert not [t for t in threading.enumerate() if t.name == "bundle-adjustment" and t.is_alive()]


def test_per_image_focal_lengths():
    m, _ = _model(seed=8)
    p = _perturb(m, seed=9)
    K = p.K.copy()
    K[:, :2, :2] *= (1.0 + 0.02 * np.random.default_rng(10).standard_normal(len(K)))[:, None, None]
    p = replace(p, K=K, P=projection_from_pose(K, p.R, p.C))
    out = bundle_adjust(p, refine_focal=True, shared_focal=False)
    assert out.mean_reprojection_error() < 1e-3
    assert np.ptp(out.K[:, 0, 0]) > 0  # each image kept its own focal length


def test_radial_lens_model_round_trips_to_machine_precision():
    from core.geometry import radial_distort, radial_undistort

    rng = np.random.default_rng(0)
    x = rng.uniform(-0.7, 0.7, size=(2000, 2))
    for k in (-0.2, -0.05, 0.0, 0.1, 0.3):
        np.testing.assert_allclose(radial_undistort(radial_distort(x, k), k), x, atol=1e-14)
    # beyond the fold of a barrel lens (r = 1 / sqrt(-3k)) no undistorted point exists
    assert np.isnan(radial_undistort(np.array([[2.0, 0.0]]), -0.3)).all()


def _distorted(m, k):
    """The model's observations as a lens with radial term k would record them (square pixels)."""
    from core.geometry import through_lens

    xy = m.tracks.xy.copy()
    for i in range(m.n_images):
        seen = m.tracks.image == i
        xy[seen] = through_lens(xy[seen], m.K[i], k, distort=True)
    return replace(m, tracks=replace(m.tracks, xy=xy))


def test_a_distorted_lens_is_refined_with_its_focal_length():
    """Issue 16: with a real lens's distortion, refining the focal length alone pulls it off; with the radial
    term refined too, focal length and k come back (exact data, a 4 % wrong prior)."""
    m, _ = _model(seed=4)
    lens = _distorted(m, -0.12)
    start = _perturb(lens, seed=5, focal=1.04)
    pinhole = bundle_adjust(start, refine_focal=True)
    radial = bundle_adjust(bundle_adjust(start, refine_focal=True, radial=True), refine_focal=True, radial=True)
    f_true = m.K[0, 0, 0]
    assert abs(pinhole.K[0, 0, 0] / f_true - 1) > 0.05 and pinhole.mean_reprojection_error() > 0.05  # 24 %, 0.09 px
    assert radial.K[0, 0, 0] == pytest.approx(f_true, rel=1e-5)
    assert radial.K[0, 0, 0] == radial.K[0, 1, 1]  # one focal length: square pixels
    np.testing.assert_allclose(radial.info["radial"], -0.12, atol=1e-6)
    assert radial.mean_reprojection_error() < 1e-4
    np.testing.assert_allclose(radial.tracks.xy, m.tracks.xy, atol=1e-4)  # observations undistorted again


def test_the_export_of_a_radial_model_is_read_back_with_its_lens(tmp_path):
    import pycolmap

    from core.io.colmap_model import write_sparse

    m, _ = _model(seed=6)
    out = bundle_adjust(bundle_adjust(_perturb(_distorted(m, -0.08), seed=7, focal=1.02), refine_focal=True,
                                      radial=True), refine_focal=True, radial=True)
    write_sparse(out, tmp_path / "sparse")
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    cam = rec.cameras[1]
    assert cam.model.name == "SIMPLE_RADIAL" and cam.params[3] == pytest.approx(-0.08, abs=1e-5)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-3  # COLMAP's own projection through the lens agrees
