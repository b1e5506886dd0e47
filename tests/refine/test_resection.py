"""Images that no triplet placed are registered from the model's points, exactly on exact data."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from core.tracks import build_tracks
from core.model import Model
from core.pipeline import Inputs, PipelineOptions, refine
from core.recovery.triangulate import to_euclidean, triangulate
from core.refine.resection import MIN_INLIERS, MIN_INLIERS_PER_DOF, register_remaining
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _scene(noise=0.0, seed=0):
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=800, seed=seed))
    graph = measure(scene, MeasureOptions(noise_px=noise, calibrated=True, exact=noise == 0, seed=seed))
    return scene, graph, build_tracks(graph)


def _true_model(scene, graph, tracks, registered) -> Model:
    """The scene's own cameras for the `registered` images, and the points they triangulate."""
    P = np.full((scene.n_cameras, 3, 4), np.nan)
    P[registered] = scene.P[registered]
    R = np.where(registered[:, None, None], scene.R, np.nan)
    C = np.where(registered[:, None], scene.C, np.nan)
    t = tracks.restrict_images(registered, min_length=2)
    X = to_euclidean(triangulate(P, t, registered)[0])
    return Model(list(graph.names), graph.sizes.copy(), registered.copy(), P, X, t, K=graph.K.copy(), R=R, C=C,
                 metric=True)


def test_a_left_out_camera_is_registered_exactly():
    scene, graph, tracks = _scene()
    registered = np.ones(scene.n_cameras, bool)
    registered[[2, 5]] = False
    model, added = register_remaining(_true_model(scene, graph, tracks, registered), graph, tracks)
    assert sorted(added) == [2, 5] and model.registered.all() and "anchored" not in model.info  # P3P placed them
    for j in (2, 5):
        assert np.abs(model.R[j] - scene.R[j]).max() < 1e-8
        assert np.linalg.norm(model.C[j] - scene.C[j]) < 1e-8 * np.linalg.norm(scene.C[j] - scene.C[0])
    assert model.mean_reprojection_error() < 1e-6  # every point triangulated again with the new cameras


def test_noisy_resection_stays_within_the_noise():
    scene, graph, tracks = _scene(noise=0.5, seed=1)
    registered = np.ones(scene.n_cameras, bool)
    registered[3] = False
    model, added = register_remaining(_true_model(scene, graph, tracks, registered), graph, tracks, seed=1)
    spacing = np.median(np.linalg.norm(np.diff(scene.C, axis=0), axis=1))
    assert added == [3] and np.linalg.norm(model.C[3] - scene.C[3]) < 0.01 * spacing


def _one_left_out(image: int, n: int, noise=0.0, seed=0):
    """A scene, its graph, its tracks with only the first n observations of `image`, and every image registered
    but that one."""
    scene, graph, tracks = _scene(noise=noise, seed=seed)
    registered = np.ones(scene.n_cameras, bool)
    registered[image] = False
    return scene, graph, _keeping(tracks, image, n), registered


def _keeping(tracks, image: int, n: int):
    """`tracks` with only the first n observations of `image`."""
    mine = np.flatnonzero(tracks.image == image)
    drop = np.zeros(len(tracks.image), bool)
    drop[mine[n:]] = True
    return type(tracks)(tracks.track[~drop], tracks.image[~drop], tracks.keypoint[~drop], tracks.xy[~drop],
                        tracks.n_tracks)


def _without_pairs(graph, image: int, but: int = 0):
    """`graph` without the verified pairs of `image`, but for its first `but`."""
    keep = ~np.any(graph.pairs == image, axis=1)
    keep[np.flatnonzero(~keep)[:but]] = True
    return replace(graph, pairs=graph.pairs[keep], inliers=[m for m, k in zip(graph.inliers, keep) if k],
                   F=graph.F[keep], E=graph.E[keep])


def test_an_image_that_sees_too_few_model_points_is_not_registered():
    # too few for P3P, and no verified pair to anchor it on
    scene, graph, few, registered = _one_left_out(4, MIN_INLIERS - 1)
    model, added = register_remaining(_true_model(scene, graph, few, registered), _without_pairs(graph, 4), few)
    assert added == [] and not model.registered[4]
    # with its pairs, too few even for the distance along one
    scene, graph, few, registered = _one_left_out(4, MIN_INLIERS_PER_DOF - 1)
    model, added = register_remaining(_true_model(scene, graph, few, registered), graph, few)
    assert added == [] and not model.registered[4]


def test_an_image_that_sees_a_few_model_points_is_anchored_on_its_pair_exactly():
    """Fewer points than P3P asks for: the pair's relative pose and those points place the image."""
    scene, graph, few, registered = _one_left_out(4, 2 * MIN_INLIERS_PER_DOF)
    model, added = register_remaining(_true_model(scene, graph, few, registered), graph, few)
    assert added == [4] and model.info["anchored"] == [4]
    assert np.abs(model.R[4] - scene.R[4]).max() < 1e-8
    assert np.linalg.norm(model.C[4] - scene.C[4]) < 1e-8 * np.linalg.norm(scene.C[4] - scene.C[0])


def test_a_noisy_anchored_image_stays_within_the_noise():
    scene, graph, few, registered = _one_left_out(5, 2 * MIN_INLIERS_PER_DOF, noise=0.5, seed=2)
    model, added = register_remaining(_true_model(scene, graph, few, registered), graph, few, seed=2)
    spacing = np.median(np.linalg.norm(np.diff(scene.C, axis=0), axis=1))
    assert added == [5] and np.linalg.norm(model.C[5] - scene.C[5]) < 0.02 * spacing


def test_an_image_whose_pair_disagrees_with_its_points_is_not_anchored():
    """Its points as a camera turned 1 degree would see them: they pull the pose off its only pair, which then
    fits it far worse than the pair's own F does, and the image is left out rather than placed between the two."""
    from core.geometry import rotation_about

    scene, graph, few, registered = _one_left_out(4, 2 * MIN_INLIERS_PER_DOF)
    one = _without_pairs(graph, 4, but=1)
    model, added = register_remaining(_true_model(scene, graph, few, registered), one, few)
    assert added == [4]  # as measured: placed
    K = graph.K[4]
    H = K @ rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(1.0)) @ np.linalg.inv(K)
    mine = few.image == 4
    x = np.c_[few.xy[mine], np.ones(int(mine.sum()))] @ H.T
    xy = few.xy.copy()
    xy[mine] = x[:, :2] / x[:, 2:]
    turned = type(few)(few.track, few.image, few.keypoint, xy, few.n_tracks)
    model, added = register_remaining(_true_model(scene, graph, turned, registered), one, turned)
    assert added == [] and not model.registered[4]


def test_refine_leaves_out_a_model_whose_cameras_all_joined_a_larger_one():
    scene, graph, tracks = _scene()
    big = np.ones(scene.n_cameras, bool)
    big[6] = False
    small = np.zeros(scene.n_cameras, bool)
    small[[5, 6, 7]] = True
    models = [_true_model(scene, graph, tracks, big), _true_model(scene, graph, tracks, small)]
    models = [replace(m, info={"part": k}) for k, m in enumerate(models)]
    inputs = Inputs("synthetic", Path("."), graph, tracks, "ground truth")
    out, notes = refine(models, PipelineOptions(bundle_adjustment=False), inputs=inputs)
    assert len(out) == 1 and out[0].registered.all() and out[0].info["resected"] == [6]
    assert any("model 2 of 2 is left out" in n for n in notes)
    # without resection both models stay
    out, _ = refine(models, PipelineOptions(bundle_adjustment=False, resection=False), inputs=inputs)
    assert [m.n_registered for m in out] == [7, 3]


def test_a_resected_image_takes_the_model_s_shared_camera():
    """A self-calibrated model of one camera stays one: otherwise BA refines a focal length per image."""
    from core.refine.euclidean import shares_intrinsics

    scene, graph, tracks = _scene()
    registered = np.ones(scene.n_cameras, bool)
    registered[2] = False
    model = _true_model(scene, graph, tracks, registered)
    K = model.K.copy()
    K[:, 0, 2] += 1.5  # a self-calibrated principal point, off the image centre
    model = replace(model, K=K, info={"metric_upgrade": {"focal_px": float(K[0, 0, 0])}})
    grown, added = register_remaining(model, graph, tracks)
    assert added == [2] and shares_intrinsics(grown)
    assert np.array_equal(grown.K[2], K[0])


def test_a_camera_that_does_not_fit_its_points_waits_out_the_self_calibration_for_the_resection():
    """A projective model with one camera in a wrong place: the upgrade of the others is exact, and the
    resection places it again from their points."""
    from core.refine.filtering import misfit_cameras

    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=800, seed=0))
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=0))
    tracks = build_tracks(graph)
    rng = np.random.default_rng(0)
    H = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    P = scene.P @ H
    others = np.ones(scene.n_cameras, bool)
    others[3] = False
    X = to_euclidean(triangulate(P, tracks, others)[0])  # the points of the seven right cameras
    everyone = np.ones(scene.n_cameras, bool)
    assert not misfit_cameras(P, tracks, X, everyone).any()
    P[3] += 0.02 * np.linalg.norm(P[3]) * rng.normal(size=(3, 4))
    assert np.flatnonzero(misfit_cameras(P, tracks, X, everyone)).tolist() == [3]
    model = Model(list(graph.names), graph.sizes.copy(), everyone, P, X, tracks, metric=False)
    inputs = Inputs("synthetic", Path("."), graph, tracks, "none")
    out, notes = refine([model], PipelineOptions(bundle_adjustment=False), inputs=inputs)
    m = out[0]
    assert m.info["metric_upgrade"]["misfit"] == [graph.names[3]]
    assert any("do not fit their points" in n for n in notes)
    assert m.registered.all() and m.info["resected"] == [3]
    np.testing.assert_allclose(m.K[:, 0, 0], scene.K[:, 0, 0], rtol=1e-6)  # the seven alone fix the focal length
    assert m.mean_reprojection_error() < 1e-6


def test_the_upgrade_gives_no_point_to_a_track_left_with_one_camera():
    """A track seen by a misfit camera and one other has no point once the misfit waits out the upgrade: a
    one-view solve returns that camera's centre, which projects to nothing and set BA's error to NaN."""
    from core.pipeline import _upgrade

    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=800, seed=0))
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=0))
    tracks = build_tracks(graph)
    pair = np.flatnonzero(np.bincount(tracks.track[np.isin(tracks.image, [3, 5])], minlength=tracks.n_tracks) == 2)
    keep = ~np.isin(tracks.track, pair[:20]) | np.isin(tracks.image, [3, 5])  # 20 tracks seen by 3 and 5 only
    tracks = tracks.observations(keep)
    P = scene.P.copy()
    everyone = np.ones(scene.n_cameras, bool)
    X = to_euclidean(triangulate(P, tracks, everyone)[0])
    P[3] += 0.02 * np.linalg.norm(P[3]) * np.random.default_rng(0).normal(size=(3, 4))
    model = Model(list(graph.names), graph.sizes.copy(), everyone, P, X, tracks, metric=False)
    m = _upgrade(model, PipelineOptions(bundle_adjustment=False), cancel=None)
    assert m.info["metric_upgrade"]["misfit"] == [graph.names[3]] and not m.registered[3]
    views = np.bincount(m.tracks.track[m.registered[m.tracks.image]], minlength=m.tracks.n_tracks)
    assert views.min() >= 2
    assert m.mean_reprojection_error() < 1e-6
