"""The reprojection error over every observation (EVALUATION.md), not only over those the cleaning kept."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from core.geometry import projection_from_pose, through_lens
from core.model import Model
from core.refine.filtering import all_observation_errors, clean
from core.synthetic import SceneOptions, make_scene
from core.tracks import Tracks


def _exact_model(seed: int = 0, n: int = 8):
    """Cameras and points of a synthetic scene, and its tracks with one keypoint per observation."""
    sc = make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=1200, seed=seed))
    x, vis = sc.project(), sc.visible
    keep = vis.sum(axis=0) >= 2
    track, image = np.nonzero(vis[:, keep].T)
    t = Tracks(track, image, np.arange(len(track)), x[:, keep][image, track].copy(), int(keep.sum()))
    return Model([f"{i}.png" for i in range(n)], sc.sizes, np.ones(n, bool), projection_from_pose(sc.K, sc.R, sc.C),
                 sc.points[keep], t, K=sc.K.copy(), R=sc.R.copy(), C=sc.C.copy(), metric=True)


def test_exact_data_reprojects_exactly_over_all_observations():
    m = _exact_model()
    a = all_observation_errors(m, m.tracks)
    assert len(a.errors) == len(m.tracks.track) and a.observations_removed == a.points_removed == 0
    assert a.errors.max() < 1e-8


def test_what_the_cleaning_removed_is_counted_and_measured():
    m = _exact_model(seed=1)
    rng = np.random.default_rng(1)
    bad = rng.random(len(m.tracks.track)) < 0.05
    xy = m.tracks.xy.copy()
    xy[bad] += rng.choice([-30.0, 30.0], size=(int(bad.sum()), 2))
    observed = replace(m.tracks, xy=xy)
    cleaned = clean(replace(m, tracks=observed))
    a = all_observation_errors(cleaned, observed)
    assert len(a.errors) == len(observed.track) and a.unprojectable == 0
    assert a.observations_removed == len(observed.track) - len(cleaned.tracks.track) >= 0.9 * bad.sum()
    assert a.mean > 10 * a.inlier_errors.mean()  # the 30 px outliers are in the figure over all observations
    # a track the model lost whole is triangulated again from its observations with the model's cameras
    drop = np.zeros(cleaned.tracks.n_tracks, bool)
    drop[np.flatnonzero(cleaned.tracks.lengths >= 3)[:5]] = True
    fewer = replace(cleaned, tracks=cleaned.tracks.select(~drop), points=cleaned.points[~drop])
    b = all_observation_errors(fewer, observed)
    assert b.points_removed == a.points_removed + 5 and len(b.errors) == len(a.errors)
    assert abs(b.mean - a.mean) < 0.05 * a.mean


def test_a_lens_is_undone_before_measuring():
    """A model with a radial term holds undistorted tracks; the input's pixels are the lens's."""
    m = _exact_model(seed=2)
    k = -0.1
    distorted = m.tracks.xy.copy()
    for i in range(m.n_images):
        seen = m.tracks.image == i
        distorted[seen] = through_lens(distorted[seen], m.K[i], k, distort=True)
    lens = replace(m, info={"radial": np.full(m.n_images, k)})
    a = all_observation_errors(lens, replace(m.tracks, xy=distorted))
    assert a.errors.max() < 1e-6
