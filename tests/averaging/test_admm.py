"""ADMM averaging: fixed points, constraint satisfaction, stopping rule and IRLS."""

import numpy as np
import pytest

from core.averaging.admm import AveragingOptions, average
from core.averaging.nview import PairBlocks, hartley_normalisers, normalise_blocks, spectrum, triplet_consistency
from core.averaging.projections import project_essential_blocks, project_paired, project_rank
from core.geometry import unit_frobenius
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure

CASES = [("random", False, "gpsfm", 6), ("random", True, "gesfm", 6), ("line", False, "r4f", 4), ("line", True, "r4e", 4)]


def blocks_and_triplets(layout, calibrated, noise, n=8, seed=0, outliers=0.0):
    s = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=80 * n, seed=seed))
    g = measure(s, MeasureOptions(exact=noise == 0, noise_px=noise, calibrated=calibrated, seed=seed))
    if calibrated:
        B = PairBlocks(n, g.pairs, unit_frobenius(g.E))
    else:
        B = normalise_blocks(PairBlocks(n, g.pairs, g.F), hartley_normalisers(g.keypoints, g.sizes))
    tri = np.array([(i, i + 1, i + 2) for i in range(n - 2)] + [(i, i + 1, i + 3) for i in range(n - 3)])
    return B, tri


def test_projections_land_in_their_sets(rng):
    Z = rng.normal(size=(20, 9, 9))
    Z = Z + np.swapaxes(Z, 1, 2)
    for r in (4, 6):
        X = project_rank(Z, r)
        assert all(spectrum(x).rank == r for x in X)
        assert np.allclose(project_rank(X, r), X)  # idempotent
    for pairs in (2, 3):
        X = project_paired(Z, pairs)
        w = np.sort(np.linalg.eigvalsh(X), axis=1)
        assert np.allclose(w[:, :pairs], -w[:, ::-1][:, :pairs])
        assert np.allclose(project_paired(X, pairs), X)
    E = project_essential_blocks(rng.normal(size=(10, 3, 3)))
    s = np.linalg.svd(E, compute_uv=False)
    assert np.allclose(s[:, 0], s[:, 1]) and np.allclose(s[:, 2], 0)


@pytest.mark.parametrize("layout,calibrated,method,rank", CASES)
def test_exact_tensors_are_a_fixed_point(layout, calibrated, method, rank):
    B, tri = blocks_and_triplets(layout, calibrated, 0.0)
    res = average(B, tri, method)
    assert res.converged and res.iterations <= 10
    assert np.abs(res.Y.blocks - B.blocks).max() < 1e-9


@pytest.mark.parametrize("layout,calibrated,method,rank", CASES)
def test_noisy_tensors_become_consistent(layout, calibrated, method, rank):
    B, tri = blocks_and_triplets(layout, calibrated, 1.0)
    before = triplet_consistency(B.triplet_matrices(tri), rank)
    res = average(B, tri, method, AveragingOptions(tolerance=1e-7, max_iterations=3000))
    after = triplet_consistency(res.Y.triplet_matrices(tri), rank)
    assert before.max() > 1e-3
    assert after.max() < 1e-4
    assert res.triplet_residual.max() < 0.3  # stays near the data
    if calibrated:  # the averaged triplets keep the paired essential spectrum
        w = np.sort(np.linalg.eigvalsh(res.Y.triplet_matrices(tri)), axis=1)
        k = rank // 2
        assert np.allclose(w[:, :k], -w[:, ::-1][:, :k], atol=1e-3 * np.abs(w).max())


def test_stopping_rule_and_iteration_cap():
    B, tri = blocks_and_triplets("random", False, 1.0)
    capped = average(B, tri, "gpsfm", AveragingOptions(max_iterations=7, tolerance=0.0))
    assert capped.iterations == 7 and not capped.converged and len(capped.primal) == 7
    loose = average(B, tri, "gpsfm", AveragingOptions(tolerance=1e-3))
    tight = average(B, tri, "gpsfm", AveragingOptions(tolerance=1e-7, max_iterations=5000))
    assert loose.converged and tight.converged and loose.iterations < tight.iterations
    assert tight.primal[-1] < 1e-7 and tight.dual[-1] < 1e-7


def test_irls_downweights_triplets_with_an_outlier_tensor(rng):
    B, tri = blocks_and_triplets("random", False, 0.5, n=10)
    bad = B.index(3, 4)
    U, _, Vt = np.linalg.svd(rng.normal(size=(3, 3)))
    B.blocks[bad] = U @ np.diag([1, 0.7, 0]) @ Vt / np.linalg.norm([1, 0.7])  # a random rank-2 tensor
    res = average(B, tri, "gpsfm", AveragingOptions(irls=True, max_iterations=400))
    has_bad = np.array([{3, 4} <= set(t) for t in tri])
    assert has_bad.any()
    assert res.weights[has_bad].max() < res.weights[~has_bad].min()


def test_averaging_that_hits_its_cap_says_so_in_the_log(caplog):
    from dataclasses import replace

    from core.benchmark.synthetic import prepare
    from core.graph.cover import build_cover
    from core.solver import SolverOptions, average_tensors

    _, g = prepare(dict(layout="random", n_cameras=8, n_points=600), 1.0, 0.0, 0)
    cover = build_cover(g, "gesfm")
    options = replace(SolverOptions(), averaging=AveragingOptions(max_iterations=3))
    with caplog.at_level("WARNING", logger="core.solver"):
        avg = average_tensors(g, cover, None, options)
    assert not avg.result.converged
    assert any("stopped at its cap of 3 iterations without converging" in r.getMessage() for r in caplog.records)
