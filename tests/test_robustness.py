"""Outlier tensors: with 20 % of the pairwise tensors replaced by random rank-2 matrices,
VC and R4 still register every camera, and stay close to the clean result."""

from copy import deepcopy
from dataclasses import replace

import numpy as np
import pytest

from core import pipeline
from core.benchmark.synthetic import prepare
from core.evaluate import pose_errors
from core.tracks import build_tracks
from core.pipeline import Inputs, PipelineOptions


def corrupt(graph, fraction: float, seed: int) -> np.ndarray:
    """Replace a fraction of the pairs' tensors by random rank-2 ones (E: random essential)."""
    rng = np.random.default_rng(seed)
    bad = rng.choice(len(graph.pairs), int(round(fraction * len(graph.pairs))), replace=False)
    for p in bad:
        U, _, Vt = np.linalg.svd(rng.normal(size=(3, 3)))
        if graph.E is not None:
            E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
            graph.E[p] = E / np.linalg.norm(E)
            i, j = graph.pairs[p]
            F = np.linalg.inv(graph.K[i]).T @ E @ np.linalg.inv(graph.K[j])
            graph.F[p] = F / np.linalg.norm(F)
        else:
            F = U @ np.diag([1.0, rng.uniform(0.3, 1.0), 0.0]) @ Vt
            graph.F[p] = F / np.linalg.norm(F)
    return bad


def solve(graph, method):
    inputs = Inputs("synthetic", None, graph, build_tracks(graph), "ground truth")
    options = replace(PipelineOptions(), method=method)
    _, _, cover = pipeline.make_cover(graph, options)
    avg = pipeline.run_averaging(inputs, cover, options)
    return cover, pipeline.run_recovery(inputs, avg, options)


@pytest.mark.parametrize("method", ["vc", "r4"])
@pytest.mark.parametrize("seed", [1, 4])
def test_outlier_tensors_are_rejected(method, seed):
    results = {}
    for fraction in (0.0, 0.2):
        scene, graph = prepare(dict(layout="kitti", n_cameras=20, n_points=2000), 0.5, 0.0, 0)
        bad = corrupt(graph, fraction, seed=seed)
        cover, models = solve(graph, method)
        assert len(models) == 1 and models[0].n_registered == 20
        results[fraction] = pose_errors(models[0].R, models[0].C, models[0].registered, scene.R, scene.C).mean_position
        if fraction:
            good = np.ones(len(graph.pairs), bool)
            good[bad] = False
            assert np.mean(~cover.pair_kept[bad]) > 0.95  # nearly every outlier tensor is screened out
            assert cover.pair_kept[good].all()  # and no good one
    # before BA, mean baseline 1.34 m. Measured on seeds 1-4: VC 0.012 m clean, 0.013-0.038 m with
    # outliers; R4 0.056 m clean, 0.042-0.165 m with outliers.
    assert results[0.2] < 4 * results[0.0] + 0.01


def test_outlier_tensors_uncalibrated_still_register_everything_whatever_the_rounding():
    scene, graph = prepare(dict(layout="kitti", n_cameras=20, n_points=2000), 0.5, 0.0, 0)
    graph.K, graph.E = None, None
    corrupt(graph, 0.2, seed=1)
    errors = []
    for perturb in (False, True):
        g = deepcopy(graph)
        if perturb:  # what other BLAS kernels change: the signs of F and of SVD vectors, the last digits
            rng = np.random.default_rng(0)
            g.F[rng.random(len(g.F)) < 0.5] *= -1
            g.keypoints = [k + 1e-9 * rng.normal(size=k.shape) for k in g.keypoints]
        cover, models = solve(g, "vc")
        assert len(models) == 1 and models[0].n_registered == 20
        errors.append(models[0].mean_reprojection_error())
    # before BA; measured 1.269 px both ways (1.28 clean). Before the fix of issue 13 the frame of the
    # collinear triplets followed those signs: 1.7 px here, 17-21 px under OpenBLAS's Haswell and
    # Prescott kernels, and 1.5-97 px over 20 such perturbations.
    assert errors[0] < 5.0
    assert abs(errors[1] - errors[0]) < 1e-3 * errors[0]


def test_a_fixed_seed_gives_the_same_result():
    out = []
    for _ in range(2):
        scene, graph = prepare(dict(layout="mixed", n_cameras=12, n_points=1000), 0.5, 0.1, 3)
        _, models = solve(graph, "vc")
        out.append(models[0].C)
    assert np.array_equal(out[0], out[1])
