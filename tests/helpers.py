"""Small helpers the tests share: run the solver on a synthetic scene, compare results field by field."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from core.graph.cover import build_cover
from core.tracks import build_tracks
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
    from core.tracks import Tracks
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


def assert_same_tree(a, b, path: str = "value") -> None:
    """`a` and `b` equal all the way down, types included (dataclasses, containers, arrays, NaN)."""
    import dataclasses

    assert type(a) is type(b), f"{path}: {type(a).__name__} against {type(b).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same_tree(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            assert_same_tree(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tree(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), path
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b), path
    else:
        assert a == b, f"{path}: {a!r} against {b!r}"


def synthetic_result(layout: str = "mixed", n: int = 8, method: str = "vc", seed: int = 1, virtual_cameras: str = "on",
                     refine: str = "tracks"):
    """A small Result from a synthetic scene (no images, no front end): some triplets collinear, some not.

    Built with the same pipeline stages the GUI calls, minus BA (so it takes a fraction of a second).
    """
    from core import pipeline
    from core.tracks import build_tracks
    from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure

    scene = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=60 * n, seed=seed))
    g = measure(scene, MeasureOptions(noise_px=0.3, calibrated=True, seed=seed))
    inputs = pipeline.Inputs("tracks", Path(f"synthetic-{layout}"), g, build_tracks(g), "synthetic (exact K)")
    o = pipeline.PipelineOptions(method=method, bundle_adjustment=False)
    o = replace(o, solver=replace(o.solver, virtual_cameras=virtual_cameras, refine=refine))
    m, d, cover = pipeline.make_cover(g, o)
    avg = pipeline.run_averaging(inputs, cover, o)
    models = pipeline.run_recovery(inputs, avg, o)
    t = {k: 0.01 for k in ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment", "total")}
    return pipeline.Result(inputs, m, d, cover, avg, models, models, t, o)
