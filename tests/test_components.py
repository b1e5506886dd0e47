"""A viewing graph that falls apart gives one model per part, each exported on its own."""

import numpy as np

from core import pipeline
from core.tracks import build_tracks
from core.pipeline import Inputs, PipelineOptions
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def split_graph(graph, groups):
    """Keep only the pairs inside each group of images."""
    g = np.zeros(graph.n_images, int)
    for k, members in enumerate(groups):
        g[list(members)] = k
    keep = g[graph.pairs[:, 0]] == g[graph.pairs[:, 1]]
    graph.pairs = graph.pairs[keep]
    graph.F = graph.F[keep]
    graph.E = graph.E[keep]
    graph.inliers = [m for m, k in zip(graph.inliers, keep) if k]
    graph.putative = [m for m, k in zip(graph.putative, keep) if k]
    return graph


def test_two_parts_give_two_models_and_two_sparse_folders(tmp_path):
    import pycolmap

    s = make_scene(SceneOptions(layout="ring", n_cameras=14, n_points=1000))
    graph = split_graph(measure(s, MeasureOptions(noise_px=0.5, calibrated=True)), [range(0, 8), range(8, 14)])
    inputs = Inputs("synthetic", tmp_path, graph, build_tracks(graph), "ground truth")
    options = PipelineOptions(method="vc")
    _, decision, cover = pipeline.make_cover(graph, options)
    avg = pipeline.run_averaging(inputs, cover, options)
    before = pipeline.run_recovery(inputs, avg, options)
    assert sorted(m.n_registered for m in before) == [6, 8]
    seen = []
    models, notes = pipeline.refine(before, options, progress=lambda stage, f, msg: seen.append((stage, f, msg)))
    # issue 18 item 6: bundle adjustment reports each round of each model, each model by its share of cameras
    fractions = [f for _, f, _ in seen]
    assert {stage for stage, _, _ in seen} == {"bundle_adjustment"} and fractions == sorted(fractions)
    assert fractions[-1] == 1.0 and any(0 < f < 1 for f in fractions)
    assert any(msg.startswith("model 2 of 2: bundle adjustment, round 2 of 2") for _, _, msg in seen)
    assert abs(next(f for _, f, msg in seen if msg.startswith("model 2 of 2")) - 8 / 14) < 1e-9
    result = pipeline.Result(inputs, "vc", decision, cover, avg, before, models, {"total": 0.0}, options,
                             ["the viewing graph falls apart: 2 separate models"])
    out = pipeline.write_outputs(result, tmp_path / "out")
    for k, n in ((0, 8), (1, 6)):
        rec = pycolmap.Reconstruction(str(out / "sparse" / str(k)))
        assert rec.num_reg_images() == n
    report = result.report()
    assert report["n_registered"] == 14 and len(report["models"]) == 2
