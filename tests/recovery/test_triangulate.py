"""Triangulation, reprojection errors (the filters' and the Model's) and depths work on observations a bounded
chunk at a time: the answer must not depend on the chunk's size (only the normal matrices' sums are regrouped,
so up to rounding)."""

import numpy as np

from core.model import Model
from core.recovery import triangulate as tri
from core.refine.filtering import pixel_errors
from core.synthetic import SceneOptions, make_scene
from core.tracks import Tracks


def _tracks(scene, noise_px: float, seed: int = 0) -> Tracks:
    img, pt = np.nonzero(scene.visible)
    order = np.lexsort((img, pt))
    img, pt = img[order], pt[order]
    xy = scene.project()[img, pt] + np.random.default_rng(seed).normal(0, noise_px, (len(img), 2))
    return Tracks(pt, img, np.arange(len(img)), xy, scene.visible.shape[1])


def test_chunked_observations_give_the_same_points_errors_and_depths(monkeypatch):
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=12, n_points=600, seed=3))
    t = _tracks(scene, 0.5)
    registered = np.ones(scene.n_cameras, bool)
    registered[4] = False
    P = scene.P.copy()
    P[4] = np.nan
    whole_X, whole_views = tri.triangulate(P, t, registered)
    X = tri.to_euclidean(whole_X)
    Xh = np.c_[X, np.ones(len(X))]
    whole_err, whole_depth = pixel_errors(P, t, X), tri.depths(P, Xh, t.image, t.track)
    model = Model([f"{k}.png" for k in range(scene.n_cameras)], np.tile([1226, 370], (scene.n_cameras, 1)),
                  registered, P, np.nan_to_num(X), t)
    whole_model_err = model.reprojection_errors()
    assert len(whole_model_err) == registered[t.image].sum()
    assert len(t.track) > 1000 and len(t.track) < tri.CHUNK

    monkeypatch.setattr(tri, "CHUNK", 97)  # many chunks, one cut inside most tracks
    X_c, views_c = tri.triangulate(P, t, registered)
    np.testing.assert_array_equal(views_c, whole_views)
    np.testing.assert_allclose(tri.to_euclidean(X_c), X, rtol=0, atol=1e-9 * np.abs(X[np.isfinite(X)]).max())
    np.testing.assert_array_equal(pixel_errors(P, t, X), whole_err)
    np.testing.assert_array_equal(model.reprojection_errors(), whole_model_err)
    np.testing.assert_allclose(tri.depths(P, Xh, t.image, t.track), whole_depth, rtol=1e-12, equal_nan=True)
    seen = registered[t.image]
    assert np.mean(whole_depth[seen] > 0) > 0.99 and np.all(np.isnan(whole_depth[~seen]))
    assert np.all(np.isinf(whole_err[~seen])) and np.median(whole_err[seen]) < 1.0


def test_noise_free_observations_triangulate_exactly():
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=8, n_points=300, seed=1))
    t = _tracks(scene, 0.0)
    X = tri.to_euclidean(tri.triangulate(scene.P, t)[0])
    seen = np.bincount(t.track, minlength=t.n_tracks) >= 2
    np.testing.assert_allclose(X[seen], scene.points[seen], rtol=0, atol=1e-8 * np.abs(scene.points).max())
