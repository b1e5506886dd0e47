"""The n-view matrix container, normalisation, and the paper's spectral conditions."""

import numpy as np
import pytest

from core.nview import (PairBlocks, collinear_e_block_residual, hartley_normalisers, normalise_blocks,
                                  nview_from_cameras, satisfies_collinear_e, satisfies_collinear_f,
                                  satisfies_general_position, spectrum, triplet_consistency)
from core.geometry import projection_from_pose
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def cameras(layout, calibrated, n=8, seed=0):
    s = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=300, seed=seed))
    return s, (projection_from_pose(np.eye(3)[None], s.R, s.C) if calibrated else s.P)


def test_pair_blocks_round_trip_and_lookup(rng):
    n = 6
    M = rng.normal(size=(3 * n, 3 * n))
    M = M + M.T
    for i in range(n):
        M[3 * i:3 * i + 3, 3 * i:3 * i + 3] = 0
    B = PairBlocks.from_dense(M)
    assert len(B.pairs) == n * (n - 1) // 2
    assert np.allclose(B.dense(), M)
    assert np.allclose(B.block(4, 1), M[12:15, 3:6])
    assert B.index(np.array([0, 2, 5]), np.array([1, 4, 5])).tolist()[:2] == [B._index[(0, 1)], B._index[(2, 4)]]
    assert B.index(5, 5) == -1
    T = B.triplet_matrices(np.array([[4, 0, 2]]))[0]
    assert np.allclose(T, T.T)
    assert np.allclose(T[3:6, 6:9], M[6:9, 12:15])  # sorted order (0, 2, 4)
    with pytest.raises(ValueError):
        PairBlocks(3, np.array([[1, 0]]), np.zeros((1, 3, 3)))


def test_hartley_normalisation_is_zero_mean_unit_spread(rng):
    wide = rng.uniform([0, 0], [1226, 370], size=(500, 2))
    square = rng.uniform([0, 0], [800, 800], size=(500, 2))
    N = hartley_normalisers([wide, square], np.array([[1226, 370], [800, 800]]))
    for x, Ni in zip([wide, square], N):
        y = (np.c_[x, np.ones(len(x))] @ Ni.T)[:, :2]
        assert np.allclose(y.mean(axis=0), 0, atol=1e-12)
        assert np.isclose(np.mean(np.sum(y ** 2, axis=1)), 1.0)
    assert not np.isclose(N[0, 0, 0], N[0, 1, 1])  # the wide image gets an anisotropic scaling
    assert np.isclose(N[1, 0, 0], N[1, 1, 1])


def test_normalised_blocks_keep_the_epipolar_constraint():
    s = make_scene(SceneOptions(layout="random", n_cameras=4, n_points=200))
    g = measure(s, MeasureOptions(exact=True, calibrated=False))
    N = hartley_normalisers(g.keypoints, g.sizes)
    B = normalise_blocks(PairBlocks(4, g.pairs, g.F), N)
    assert np.allclose(np.linalg.norm(B.blocks, axis=(1, 2)), 1.0)
    for p, (i, j) in enumerate(g.pairs):
        xi, xj = g.inlier_points(p)
        yi = np.c_[xi, np.ones(len(xi))] @ N[i].T
        yj = np.c_[xj, np.ones(len(xj))] @ N[j].T
        assert np.abs(np.einsum("ki,ij,kj->k", yi, B.blocks[p], yj)).max() < 1e-10


@pytest.mark.parametrize("calibrated", [False, True])
def test_general_position_is_rank_6_with_3_3_signature(calibrated):
    _, P = cameras("random", calibrated)
    M = nview_from_cameras(P).dense()
    assert satisfies_general_position(M)
    assert not satisfies_collinear_f(M)


def test_collinear_f_satisfies_theorem_2():
    _, P = cameras("line", False)
    M = nview_from_cameras(P).dense()
    assert satisfies_collinear_f(M)
    assert not satisfies_general_position(M)
    s = spectrum(M)
    assert (s.rank, s.n_positive, s.n_negative) == (4, 2, 2)


def test_collinear_e_satisfies_theorem_1():
    _, P = cameras("line", True)
    M = nview_from_cameras(P).dense()
    assert satisfies_collinear_e(M)
    w = spectrum(M).eigenvalues[:4]
    assert np.allclose(np.abs(w), np.abs(w[0]))
    # a general-position E fails condition 1, a rescaled collinear F fails condition 2
    _, Pg = cameras("random", True)
    assert not satisfies_collinear_e(nview_from_cameras(Pg).dense())
    _, Pf = cameras("line", False)
    Mf = nview_from_cameras(Pf).dense()
    assert collinear_e_block_residual(Mf / np.abs(spectrum(Mf).eigenvalues[0])) > 1e-3


def test_triplet_consistency_score():
    s = make_scene(SceneOptions(layout="random", n_cameras=5, n_points=300))
    exact = measure(s, MeasureOptions(exact=True, calibrated=False))
    noisy = measure(s, MeasureOptions(noise_px=1.0, calibrated=False))
    tri = np.array([[0, 1, 2], [1, 3, 4], [0, 2, 4]])
    for g, lo, hi in ((exact, 0, 1e-12), (noisy, 1e-6, 0.2)):
        N = hartley_normalisers(g.keypoints, g.sizes)
        c = triplet_consistency(normalise_blocks(PairBlocks(5, g.pairs, g.F), N).triplet_matrices(tri))
        assert np.all((c >= lo) & (c <= hi))


@pytest.mark.parametrize("layout", ["random", "line"])
def test_realisability_is_zero_for_consistent_triplets_and_sees_a_wrong_tensor_when_collinear(layout):
    from core.nview import triplet_realisability

    s = make_scene(SceneOptions(layout=layout, n_cameras=6, n_points=300, seed=1))
    g = measure(s, MeasureOptions(exact=True, calibrated=False))
    N = hartley_normalisers(g.keypoints, g.sizes)
    B = normalise_blocks(PairBlocks(6, g.pairs, g.F), N)
    tri = np.array([[0, 1, 2], [1, 3, 4], [0, 2, 5], [2, 3, 5]])
    assert triplet_realisability(B.triplet_matrices(tri)).max() < 1e-9
    rng = np.random.default_rng(0)  # a random rank-2 tensor in place of pair (0, 2)
    U, _, Vt = np.linalg.svd(rng.normal(size=(3, 3)))
    B.blocks[B.index(0, 2)] = U @ np.diag([0.8, 0.6, 0.0]) @ Vt
    M = B.triplet_matrices(tri[:1])
    assert triplet_realisability(M)[0] > 0.05
    if layout == "line":  # the energy beyond rank 6 hardly sees it: rank 4 leaves two spare dimensions
        assert triplet_consistency(M)[0] < 0.25 * triplet_realisability(M)[0]
