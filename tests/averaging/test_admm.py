"""ADMM averaging: fixed points, constraint satisfaction, stopping rule and IRLS."""

import numpy as np
import pytest

from core.averaging.admm import AveragingOptions, average
from core.nview import PairBlocks, hartley_normalisers, normalise_blocks, spectrum, triplet_consistency
from core.averaging.projections import (project_consistent_essential, project_essential_blocks, project_paired,
                                        project_rank, triangle_norms)
from core.geometry import project_to_so3, skew, unit_frobenius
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


def calibrated_triplets(rng, m, collinear=False):
    """(m, 9, 9) consistent triplet matrices E_pq = R_p [C_p - C_q]x R_q^T, and their centres."""
    R = project_to_so3(rng.normal(size=(m, 3, 3, 3)))
    C = rng.normal(size=(m, 3, 3))
    if collinear:
        C[:, 2] = C[:, 0] + 0.7 * (C[:, 1] - C[:, 0])
    M = np.zeros((m, 9, 9))
    for p in range(3):
        for q in range(3):
            if p != q:
                M[:, 3 * p:3 * p + 3, 3 * q:3 * q + 3] = R[:, p] @ skew(C[:, p] - C[:, q]) @ np.swapaxes(R[:, q], 1, 2)
    return M, C


def test_eq8_projection_is_exact_on_consistent_triplets_and_idempotent(rng):
    for collinear in (False, True):
        M, _ = calibrated_triplets(rng, 30, collinear)
        assert np.abs(project_consistent_essential(M) - M).max() < 1e-12
        flipped = M.copy()  # an essential matrix and its negative are the same geometry
        flipped[:, 0:3, 3:6] *= -1
        flipped[:, 3:6, 0:3] *= -1
        assert np.abs(project_consistent_essential(flipped) - flipped).max() < 1e-12
    Z = rng.normal(size=(20, 9, 9))
    X = project_consistent_essential(Z + np.swapaxes(Z, 1, 2))
    assert np.abs(project_consistent_essential(X) - X).max() < 1e-12
    w = np.sort(np.linalg.eigvalsh(X), axis=1)  # it lands in GESFM's spectral set too
    assert np.allclose(w[:, :3], -w[:, ::-1][:, :3]) and np.abs(w[:, 3:6]).max() < 1e-12


def test_eq8_projection_moves_noisy_triplets_closer_to_the_truth_than_the_spectral_one(rng):
    M, _ = calibrated_triplets(rng, 200)
    noise = 0.02 * rng.normal(size=M.shape)
    N = M + noise + np.swapaxes(noise, 1, 2)
    for i in range(3):
        N[:, 3 * i:3 * i + 3, 3 * i:3 * i + 3] = 0
    assert np.linalg.norm(project_consistent_essential(N) - M) < np.linalg.norm(project_paired(N, 3) - M)


def test_triangle_norms_give_the_baselines_whatever_the_block_norms(rng):
    M, C = calibrated_triplets(rng, 10)
    M[:, 0:3, 3:6] *= 5.0  # the block norms say nothing
    M[:, 3:6, 0:3] *= 5.0
    base = np.stack([np.linalg.norm(C[:, 0] - C[:, 1], axis=1), np.linalg.norm(C[:, 0] - C[:, 2], axis=1),
                     np.linalg.norm(C[:, 1] - C[:, 2], axis=1)], axis=1)
    got = triangle_norms(M)
    assert np.allclose(got / got[:, :1], base / base[:, :1], rtol=1e-10)


@pytest.mark.parametrize("layout,calibrated,method,rank", CASES)
def test_exact_tensors_are_a_fixed_point(layout, calibrated, method, rank):
    B, tri = blocks_and_triplets(layout, calibrated, 0.0)
    res = average(B, tri, method)
    assert res.converged and res.iterations <= 10
    assert np.abs(res.Y.blocks - B.blocks).max() < 1e-9


@pytest.mark.parametrize("layout", ["random", "line"])
def test_exact_essential_matrices_are_a_fixed_point_of_eq8(layout):
    B, tri = blocks_and_triplets(layout, True, 0.0)
    res = average(B, tri, "gesfm", AveragingOptions(essential_constraints="eq8"),
                  collinear=np.full(len(tri), layout == "line"))
    assert res.converged and res.iterations <= 10 and res.essential_constraints == "eq8"
    y, b = res.Y.blocks.reshape(-1, 9), B.blocks.reshape(-1, 9)  # each block scaled to its baseline
    cos = np.abs(np.sum(y * b, 1)) / np.linalg.norm(y, axis=1) / np.linalg.norm(b, axis=1)
    assert 1 - cos.min() < 1e-12
    assert res.triplet_residual.max() < 1e-9


def test_eq8_averaging_gives_block_norms_in_proportion_to_the_baselines():
    s = make_scene(SceneOptions(layout="random", n_cameras=8, n_points=640, seed=0))
    B, tri = blocks_and_triplets("random", True, 0.0)
    res = average(B, tri, "gesfm", AveragingOptions(essential_constraints="eq8"))
    base = np.linalg.norm(s.C[B.pairs[:, 0]] - s.C[B.pairs[:, 1]], axis=1)
    used = np.unique(B.triplet_pair_index(tri))
    ratio = np.linalg.norm(res.Y.blocks[used], axis=(1, 2)) / base[used]
    assert ratio.std() / ratio.mean() < 1e-6
    spectral = average(B, tri, "gesfm")
    assert np.allclose(np.linalg.norm(spectral.Y.blocks, axis=(1, 2)), 1.0)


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


def test_no_iterations_leave_the_measured_blocks_as_they_are():
    """max_iterations=0 is the ablation's baseline: the cover's triplets on the measured tensors, not averaged."""
    B, tri = blocks_and_triplets("random", True, 0.5)
    r = average(B, tri, "gesfm", AveragingOptions(max_iterations=0))
    assert r.iterations == 0 and r.converged and np.array_equal(r.Y.blocks, B.blocks)
    assert np.array_equal(r.triplet_residual, np.zeros(len(tri)))
    moved = average(B, tri, "gesfm")  # while the averaging itself moves them
    assert np.max(np.linalg.norm(moved.Y.blocks - B.blocks, axis=(1, 2))) > 1e-4
