"""Small helpers the tests share: run the solver on a synthetic scene."""

from __future__ import annotations

import numpy as np

from core.graph.cover import build_cover
from core.graph.tracks import build_tracks
from core.solver import SolverOptions, add_virtual_cameras, average_tensors, calibrated_path, recover_models
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def solve_scene(layout: str, method: str, calibrated: bool, n: int = 10, noise: float = 0.0,
                outliers: float = 0.0, seed: int = 0, points_per_camera: int = 80, options=SolverOptions(), **scene_kw):
    scene = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=points_per_camera * n, seed=seed, **scene_kw))
    graph = measure(scene, MeasureOptions(noise_px=noise, outlier_fraction=outliers, calibrated=calibrated,
                                          exact=noise == 0 and outliers == 0, seed=seed))
    tracks = build_tracks(graph)
    cover = build_cover(graph, method, options.cover)
    virtual = add_virtual_cameras(graph, tracks, cover, calibrated_path(graph, method), options) if method == "vc" else None
    avg = average_tensors(graph, cover, virtual, options)
    models = recover_models(graph, tracks, avg, options)
    return scene, graph, tracks, cover, avg, models


def true_reprojection_error(scene, model) -> float:
    """Max pixel error when the true, noise-free observations are triangulated with the model's cameras."""
    from core.graph.tracks import Tracks
    from core.recovery.triangulate import to_euclidean, triangulate

    x = scene.project()
    vis = scene.visible & model.registered[:, None]
    img, pt = np.nonzero(vis)
    keep = np.bincount(pt, minlength=vis.shape[1])[pt] >= 2
    img, pt = img[keep], pt[keep]
    order = np.lexsort((img, pt))
    img, pt = img[order], pt[order]
    ids, trk = np.unique(pt, return_inverse=True)
    t = Tracks(trk, img, np.zeros(len(img), int), x[img, pt], len(ids))
    Xh, _ = triangulate(model.P, t, model.registered)
    X = to_euclidean(Xh)
    y = np.einsum("kij,kj->ki", model.P[t.image], np.c_[X, np.ones(len(X))][t.track])
    return float(np.abs(y[:, :2] / y[:, 2:] - t.xy).max())


def mean_baseline(scene) -> float:
    return float(np.linalg.norm(np.diff(scene.C, axis=0), axis=1).mean())
