"""Virtual cameras: their tensors are those of a real camera at the 3D point (paper eq. 6-7)."""

import numpy as np
import pytest

from core.nview import PairBlocks, satisfies_general_position
from core.geometry import fundamental_from_cameras, projection_from_pose, skew
from core.graph.cover import build_cover
from core.tracks import build_tracks
from core.solver import add_virtual_cameras, measured_blocks, normalisers
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _scene(calibrated):
    s = make_scene(SceneOptions(layout="line", n_cameras=5, n_points=500))
    g = measure(s, MeasureOptions(exact=True, calibrated=calibrated))
    t = build_tracks(g)
    c = build_cover(g, "vc")
    v = add_virtual_cameras(g, t, c, calibrated)
    return s, g, t, c, v


@pytest.mark.parametrize("calibrated", [True, False])
def test_augmented_triplets_are_rank_6_noise_free(calibrated):
    s, g, t, c, v = _scene(calibrated)
    assert v is not None and v.n == int((c.kept & c.collinear).sum())
    N = normalisers(g, calibrated)
    real = measured_blocks(g, N, calibrated)
    B = PairBlocks(g.n_images + v.n, np.concatenate([real.pairs, v.pairs]), np.concatenate([real.blocks, v.blocks]))
    for M in B.triplet_matrices(v.triplets()):
        assert satisfies_general_position(M / np.abs(M).max(), rel_tol=1e-8)
    # the collinear triplets themselves are only rank 4: that is why they need the virtual camera
    for M in B.triplet_matrices(v.triplet):
        w = np.sort(np.abs(np.linalg.eigvalsh(M)))[::-1]
        assert w[4] < 1e-10 * w[0]


def test_calibrated_virtual_tensor_is_the_essential_matrix_of_a_camera_at_the_point():
    s, g, t, c, v = _scene(True)
    pts = np.array([np.flatnonzero(s.visible[i])[k] for i, k in zip(t.image, t.keypoint)])
    for q in range(v.n):
        X = s.points[pts[v.obs[q, 0]]]
        assert len(set(pts[v.obs[q]].tolist())) == 1  # one 3D point seen in the three images
        b = v.triplet[q, 1]
        for k, i in enumerate(v.triplet[q]):
            E_true = s.R[i] @ skew(s.C[i] - X) @ s.R[b].T  # camera at X with the middle camera's orientation
            E = v.blocks[k * v.n + q]
            cos = abs(np.sum(E * E_true)) / np.linalg.norm(E) / np.linalg.norm(E_true)
            assert cos > 1 - 1e-10


def test_virtual_point_is_off_the_line_of_centres():
    s, g, t, c, v = _scene(True)
    pts = np.array([np.flatnonzero(s.visible[i])[k] for i, k in zip(t.image, t.keypoint)])
    X = s.points[pts[v.obs[:, 0]]]
    a, b = s.C[v.triplet[:, 0]], s.C[v.triplet[:, 2]]
    d = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    off = np.linalg.norm(np.cross(X - a, d), axis=1)
    along = np.linalg.norm(X - a, axis=1)
    assert np.all(off / along > 0.05)  # at least ~3 degrees off the line, seen from a


def test_auto_leaves_virtual_cameras_out_only_where_the_track_re_solve_decides():
    from core.solver import SolverOptions, builds_virtual_cameras

    assert not builds_virtual_cameras(SolverOptions(), calibrated=True)
    assert builds_virtual_cameras(SolverOptions(), calibrated=False)
    assert builds_virtual_cameras(SolverOptions(refine="none"), calibrated=True)  # the paper's chain keeps them
    assert builds_virtual_cameras(SolverOptions(virtual_cameras="on"), calibrated=True)
    assert not builds_virtual_cameras(SolverOptions(virtual_cameras="off"), calibrated=False)
    assert SolverOptions(virtual_cameras=True).virtual_cameras == "on"  # projects saved with the old flag
    with pytest.raises(ValueError, match="virtual camera setting"):
        SolverOptions(virtual_cameras="yes")


def test_reprojected_match_lies_on_the_triplets_cameras(rng):
    """Exact matches come back unchanged; noisy ones come back as the image of one point, near where they were."""
    from core.averaging.virtual import reprojected_match

    V = 50
    P = rng.normal(size=(V, 3, 3, 4))
    X = np.c_[rng.normal(size=(V, 3)) + [0, 0, 8], np.ones(V)]
    x = np.einsum("vkij,vj->vki", P, X)
    x = x / x[..., 2:3]
    assert np.abs(reprojected_match(P, x) - x).max() < 1e-10
    noisy = x.copy()
    noisy[..., :2] += 1e-3 * rng.normal(size=(V, 3, 2))
    y = reprojected_match(P, noisy)
    s = np.linalg.svd((skew(y) @ P).reshape(V, 9, 4), compute_uv=False)
    assert np.all(s[:, 3] < 1e-10 * s[:, 0])  # one point X' is seen at y in all three images
    assert np.all(np.abs(y[..., 2] - 1) < 1e-12) and np.abs(y - noisy).max() < 0.05


@pytest.mark.parametrize("calibrated", [True, False])
def test_collinear_triplets_with_virtual_cameras_are_averaged_only_through_them_where_calibrated(calibrated):
    """Calibrated, a collinear triplet with a virtual camera is recovered and stitched but not averaged
    itself (on the rank-6 sets its third eigenvalue pair is noise); uncalibrated, and with "on", it is.
    Noise-free, the paper's chain recovers the line exactly either way."""
    from core.evaluate import pose_errors
    from core.solver import SolverOptions, averages_collinear_triplets
    from tests.helpers import mean_baseline, solve_scene, true_reprojection_error

    options = SolverOptions(refine="none", virtual_cameras="on")
    assert averages_collinear_triplets(options, calibrated) is not calibrated
    assert averages_collinear_triplets(SolverOptions(average_collinear_triplets="on"), True)
    assert SolverOptions(average_collinear_triplets=True).average_collinear_triplets == "on"  # projects saved with the flag
    with pytest.raises(ValueError, match="averaging collinear triplets"):
        SolverOptions(average_collinear_triplets="yes")
    scene, graph, tracks, cover, avg, models = solve_scene("line", "vc", calibrated, n=8, options=options)
    v = avg.virtual
    real = np.all(avg.triplets < graph.n_images, axis=1)
    assert v is not None and v.n == real.sum() == avg.collinear.sum()  # every triplet of a line is collinear
    assert np.array_equal(avg.averaged, ~real if calibrated else np.ones(len(real), bool))
    assert avg.recover.all()  # all of them are still recovered and stitched
    assert len(avg.result.triplet_residual) == avg.averaged.sum()
    assert avg.result.converged
    model = models[0]
    assert model.n_registered == 8
    if calibrated:
        e = pose_errors(model.R, model.C, model.registered, scene.R, scene.C)
        assert e.mean_position / mean_baseline(scene) < 1e-8 and e.mean_rotation < 1e-8
    else:
        assert true_reprojection_error(scene, model) < 1e-6
