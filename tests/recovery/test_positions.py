"""Centres from fixed rotations and tracks: the cure for scale drift along collinear chains."""

import numpy as np

from core.evaluate import pose_errors
from core.graph.tracks import Tracks
from core.recovery.positions import refine_positions
from core.synthetic import SceneOptions, make_scene


def _scene_tracks(noise_px=0.0, outliers=0.0, seed=0, layout="line"):
    s = make_scene(SceneOptions(layout=layout, n_cameras=40, n_points=2400, seed=seed))
    rng = np.random.default_rng(seed)
    point, cam = np.nonzero(s.visible.T)
    xy = s.project()[cam, point] + rng.normal(0, noise_px, (len(point), 2))
    bad = rng.random(len(point)) < outliers
    xy[bad] = rng.uniform([0, 0], s.sizes[cam[bad]])  # wrong matches anywhere in the image
    return s, Tracks(point, cam, np.arange(len(point)), xy, len(s.points))


def _drifted(C, rate=0.02):
    """Centres whose spacing grows by `rate` per camera: the drift of a chain of triplet scales."""
    steps = np.diff(C, axis=0) * (1 + rate) ** np.arange(1, len(C))[:, None]
    return np.vstack([C[:1], C[:1] + np.cumsum(steps, axis=0)])


def test_noise_free_drift_is_removed_exactly():
    s, t = _scene_tracks()
    C0 = _drifted(s.C)
    assert pose_errors(s.R, C0, np.ones(40, bool), s.R, s.C).mean_position > 0.5
    C, X = refine_positions(s.R, C0, s.K, t, s.points + 0.3)
    e = pose_errors(s.R, C, np.ones(40, bool), s.R, s.C)
    assert e.mean_position < 1e-8 * np.linalg.norm(s.C[-1] - s.C[0])


def test_pixel_noise_leaves_a_bounded_error():
    s, t = _scene_tracks(noise_px=0.5, seed=1, layout="kitti")
    C, _ = refine_positions(s.R, _drifted(s.C), s.K, t, s.points)
    e = pose_errors(s.R, C, np.ones(40, bool), s.R, s.C)
    assert e.mean_position < 0.005 * np.linalg.norm(s.C[-1] - s.C[0])


def test_many_wrong_observations_can_defeat_it_which_the_solver_checks():
    """2 % of observations moved anywhere in the image: the angle solve may collapse part of the chain.
    The solver keeps the new centres only when the tracks reproject better, so it must reproject worse here."""
    from core.geometry import projection_from_pose
    from core.recovery.triangulate import to_euclidean, triangulate
    from core.refine.filtering import pixel_errors

    s, t = _scene_tracks(noise_px=0.5, outliers=0.02, seed=1, layout="kitti")
    C0 = _drifted(s.C)
    C, _ = refine_positions(s.R, C0, s.K, t, s.points)
    reg = np.ones(40, bool)

    def median_error(C):
        P = projection_from_pose(s.K, s.R, C)
        X = to_euclidean(triangulate(P, t, reg)[0])
        return np.median(pixel_errors(P, t, X))

    if pose_errors(s.R, C, reg, s.R, s.C).mean_position > pose_errors(s.R, C0, reg, s.R, s.C).mean_position:
        assert median_error(C) > median_error(C0)
