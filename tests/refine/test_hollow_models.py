"""No hollow models: a camera held by a handful of observations is not registered, and a model without three
such cameras is not a reconstruction, however small its reprojection error (issue 16 item 4)."""

from dataclasses import replace

import numpy as np
import pytest

from core import pipeline
from core.errors import ReconstructionError
from core.geometry import projection_from_pose
from core.tracks import Tracks
from core.model import Model
from core.pipeline import PipelineOptions
from core.refine.filtering import drop_weak_cameras, min_observations
from core.synthetic import SceneOptions, make_scene


def _model(n_points: int, n: int = 8, seed: int = 0) -> Model:
    sc = make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=n_points, seed=seed))
    x, vis = sc.project(), sc.visible
    keep = vis.sum(axis=0) >= 2
    vis, x, pts = vis[:, keep], x[:, keep], sc.points[keep]
    track, image = np.nonzero(vis.T)
    t = Tracks(track, image, np.zeros(len(track), int), x[image, track].copy(), vis.shape[1])
    return Model([f"{i}.png" for i in range(n)], sc.sizes, np.ones(n, bool), projection_from_pose(sc.K, sc.R, sc.C),
                 pts, t, K=sc.K.copy(), R=sc.R.copy(), C=sc.C.copy(), metric=True)


def test_the_thresholds_come_from_the_degrees_of_freedom():
    assert min_observations() == 9 and min_observations(focal_per_camera=True) == 11  # 3x the unknowns


def test_a_camera_that_sees_too_few_points_is_not_registered():
    m = _model(1500)
    t = m.tracks
    few = np.flatnonzero(t.image == 3)[6:]  # camera 3 keeps 6 observations
    keep = np.setdiff1d(np.arange(len(t.track)), few)
    m = replace(m, tracks=Tracks(t.track[keep], t.image[keep], t.keypoint[keep], t.xy[keep], t.n_tracks))
    out = drop_weak_cameras(m, min_observations())
    assert list(np.flatnonzero(~out.registered)) == [3] and np.isnan(out.P[3]).all()
    assert drop_weak_cameras(out, min_observations()) is out  # the others see plenty: nothing more to drop


def test_a_model_of_a_handful_of_points_is_no_reconstruction():
    m = _model(7, n=10)  # the case: 10 cameras, 7 points, a tiny error, and nothing holding the cameras
    assert m.mean_reprojection_error() < 1e-9
    with pytest.raises(ReconstructionError, match="nothing was reconstructed"):
        pipeline.refine([m], PipelineOptions())


def test_a_collapsed_focal_length_is_no_reconstruction():
    """A degenerate metric model (f ~ 0, as a failed self-calibration gave on the temple ring) reprojects well, yet no
    lens has it: COLMAP's bounds on f / long side leave its cameras out, and the report says why."""
    from core.refine.filtering import MAX_FOCAL_RATIO, MIN_FOCAL_RATIO, abnormal_cameras

    m = _model(1500)
    assert not abnormal_cameras(m).any()
    long_side = m.sizes.max(axis=1)
    K = m.K.copy()
    K[:, 0, 0] = K[:, 1, 1] = 0.5 * MIN_FOCAL_RATIO * long_side
    bad = replace(m, K=K)
    assert abnormal_cameras(bad).all()
    K[:, 0, 0] = K[:, 1, 1] = 2 * MAX_FOCAL_RATIO * long_side
    assert abnormal_cameras(replace(m, K=K)).all()
    lens = replace(m, info={"radial": np.where(np.arange(m.n_images) == 2, -1.5, 0.0)})
    assert list(np.flatnonzero(abnormal_cameras(lens))) == [2]
    with pytest.raises(ReconstructionError, match="nothing was reconstructed"):
        pipeline.refine([bad], PipelineOptions(bundle_adjustment=False))


def test_a_camera_that_its_own_pairs_contradict_is_not_registered():
    """A camera turned 40 degrees in a model (the temple ring had one 60 and one 21 degrees off in a model at
    0.17 px): its verified pairs' own rotations disagree, and it alone is flagged; the true cameras agree."""
    from core.geometry import rotation_about
    from core.refine.filtering import cameras_against_pairs
    from core.synthetic import MeasureOptions, measure

    m = _model(1500)
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=8, n_points=1500, seed=0))
    graph = measure(scene, MeasureOptions(noise_px=0.0, outlier_fraction=0.0, calibrated=True, seed=0))
    assert not cameras_against_pairs(m, graph, 15).any()
    R = m.R.copy()
    R[3] = rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(40.0)) @ R[3]
    turned = replace(m, R=R, P=projection_from_pose(m.K, R, m.C))
    assert np.flatnonzero(cameras_against_pairs(turned, graph, 15)).tolist() == [3]


def test_one_wrong_pair_of_two_does_not_condemn_a_camera():
    """A camera is judged by most of its pairs: with two, one that is wrong (the temple ring's templeSR0003,
    44 degrees off its pair of 19 matches, 1 degree off its pair of 88) does not condemn it; two do."""
    from core.geometry import fundamental_from_cameras, rotation_about
    from core.refine.filtering import cameras_against_pairs
    from core.synthetic import MeasureOptions, measure

    m = _model(1500)
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=8, n_points=1500, seed=0))
    graph = measure(scene, MeasureOptions(noise_px=0.0, outlier_fraction=0.0, calibrated=True, seed=0))
    of_3 = np.flatnonzero(np.any(graph.pairs == 3, axis=1))
    keep = ~np.any(graph.pairs == 3, axis=1)
    keep[of_3[:2]] = True
    graph = replace(graph, pairs=graph.pairs[keep], inliers=[x for x, k in zip(graph.inliers, keep) if k],
                    F=graph.F[keep], E=graph.E[keep])
    two = np.flatnonzero(np.any(graph.pairs == 3, axis=1))
    R = m.R.copy()
    R[3] = rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(40.0)) @ R[3]
    P_turned = projection_from_pose(m.K, R, m.C)

    def with_wrong(pairs):
        F = graph.F.copy()
        for p in pairs:
            a, b = graph.pairs[p]
            F[p] = fundamental_from_cameras(P_turned[a], P_turned[b])
        return replace(graph, F=F)

    assert len(two) == 2 and not cameras_against_pairs(m, graph, 15).any()
    assert not cameras_against_pairs(m, with_wrong(two[:1]), 15)[3]
    assert cameras_against_pairs(m, with_wrong(two), 15)[3]
