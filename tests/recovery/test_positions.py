"""Centres from fixed rotations and tracks: the cure for scale drift along collinear chains."""

import numpy as np

from core.evaluate import pose_errors
from core.tracks import Tracks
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


def test_r4_on_a_long_straight_trajectory_gets_its_centres_from_the_tracks():
    """45 cameras on KITTI's straightest stretch, 0.5 px noise, 10 % outlier matches. R4's stitched
    centres are 0.3 m off (its cover is one chain of consecutive triplets, each with its own scale
    error; 3 m before the two-view refinement saw every match near its model); rotations averaged
    over every pair and centres re-solved from the tracks, starting from the BATA rounds, bring them
    to 4 mm before bundle adjustment."""
    from dataclasses import replace
    from pathlib import Path

    from core import pipeline
    from core.benchmark.scale import _trajectory_scene
    from core.tracks import build_tracks
    from core.synthetic import MeasureOptions, measure

    s = _trajectory_scene(45, 60, 0)
    g = measure(s, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=True, seed=0, max_pairs_per_image=8))
    inputs = pipeline.Inputs("synthetic", Path("."), g, build_tracks(g), "ground truth")
    options = pipeline.PipelineOptions(method="r4")
    errors = {}
    for refine in ("none", "tracks"):
        o = replace(options, solver=replace(options.solver, refine=refine))
        _, _, cover = pipeline.make_cover(g, o)
        m = pipeline.run_recovery(inputs, pipeline.run_averaging(inputs, cover, o), o)[0]
        assert m.n_registered == 45
        errors[refine] = pose_errors(m.R, m.C, m.registered, s.R, s.C).mean_position
        # with the re-solve, its centres (from the stitched ones or from BATA rounds) replace the stitched ones
        assert (m.info["cameras_from"] == "stitched") == (refine == "none")
    assert errors["none"] > 10 * errors["tracks"]  # measured: 0.31 against 0.004 m
    assert errors["tracks"] < 0.02


def test_the_angle_minimum_has_no_drift_of_scale_on_forward_motion():
    """Reweighting by 1/d^2 held at the last depths has a fixed point that is not the angle cost's minimum, and
    the difference (of the order of the noise squared, summed along the road) shrinks the spacing along
    forward motion. From the true centres and rotations, with 0.5 px noise, the reweighted solve alone ends
    3.1e-5 of the span off here; the minimum of the angle cost itself, 1.0e-5."""
    s = make_scene(SceneOptions(layout="kitti", n_cameras=100, n_points=6000, seed=1))
    rng = np.random.default_rng(1)
    point, cam = np.nonzero(s.visible.T)
    xy = s.project()[cam, point] + rng.normal(0, 0.5, (len(point), 2))
    t = Tracks(point, cam, np.arange(len(point)), xy, len(s.points))
    C, _ = refine_positions(s.R, s.C, s.K, t, s.points)
    span = np.linalg.norm(s.C[-1] - s.C[0])
    assert pose_errors(s.R, C, np.ones(100, bool), s.R, s.C).mean_position < 2e-5 * span
