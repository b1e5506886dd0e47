"""The paper's pipelines recover noise-free scenes exactly, and noisy ones within measured bounds."""

import numpy as np
import pytest

from core.nview import (PairBlocks, hartley_normalisers, normalise_blocks, nview_from_cameras,
                                  satisfies_collinear_e, satisfies_collinear_f, satisfies_general_position,
                                  spectrum)
from core.errors import ReconstructionError
from core.evaluate import pose_errors
from core.geometry import projection_from_pose
from core.projective import cameras_general, triangulate_two
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
from tests.helpers import mean_baseline, solve_scene, true_reprojection_error

def collinear_e_spectrum(M, rel_tol):
    """Theorem 1, condition 1: eigenvalues l, l, -l, -l. (Condition 2 depends on the block
    scales, which triplet averaging leaves free; it is checked on the cameras' n-view matrix.)"""
    s = spectrum(M, rel_tol)
    lam = np.abs(s.eigenvalues[:4])
    return (s.rank, s.n_positive, s.n_negative) == (4, 2, 2) and np.ptp(lam) < 1e-6 * lam.max()


SETTINGS = {  # method: (layout, calibrated, condition on each averaged triplet)
    "gpsfm": ("random", False, satisfies_general_position),
    "gesfm": ("random", True, satisfies_general_position),
    "r4f": ("line", False, satisfies_collinear_f),
    "r4e": ("line", True, collinear_e_spectrum),
}


@pytest.mark.parametrize("n", [5, 20, 50])
@pytest.mark.parametrize("setting", list(SETTINGS))
def test_noise_free_recovery_is_exact(setting, n):
    layout, calibrated, condition = SETTINGS[setting]
    method = "r4" if setting.startswith("r4") else setting
    scene, graph, tracks, cover, avg, models = solve_scene(layout, method, calibrated, n=n)
    assert avg.method == setting
    assert len(models) == 1 and models[0].n_registered == n
    model = models[0]
    # every averaged triplet satisfies the paper's conditions (a sample of them for speed)
    M = avg.result.Y.triplet_matrices(avg.triplets[:: max(1, len(avg.triplets) // 12)])
    assert all(condition(m / np.abs(m).max(), rel_tol=1e-7) for m in M)
    # the n-view matrix of the recovered cameras satisfies them globally
    if calibrated:  # R [I | -C]: each V_i must stay a rotation, so no per-camera scaling here
        P = projection_from_pose(np.eye(3)[None], model.R, model.C)
    else:
        P = avg.N @ model.P
        P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    global_ok = {"gpsfm": satisfies_general_position, "gesfm": satisfies_general_position,
                 "r4f": satisfies_collinear_f, "r4e": satisfies_collinear_e}[setting]
    Mg = nview_from_cameras(P).dense()
    assert global_ok(Mg / np.abs(Mg).max(), rel_tol=1e-7)
    # the true points reproject exactly
    assert true_reprojection_error(scene, model) < 1e-6
    if calibrated:
        e = pose_errors(model.R, model.C, model.registered, scene.R, scene.C)
        assert e.mean_position / mean_baseline(scene) < 1e-6
        assert e.mean_rotation < 1e-6


# Bounds measured on seeds 0-2 (worst seen x ~2), 10 cameras, 0.5 px noise:
# position error relative to the mean baseline, before bundle adjustment.
NOISY = [("gesfm", "random", True, 0.01), ("vc", "random", True, 0.01), ("r4", "line", True, 0.12),
         ("vc", "kitti", True, 0.15), ("vc", "mixed", True, 0.05)]


@pytest.mark.parametrize("method,layout,calibrated,bound", NOISY)
def test_noisy_recovery_is_bounded(method, layout, calibrated, bound):
    scene, graph, tracks, cover, avg, models = solve_scene(layout, method, calibrated, n=10, noise=0.5, seed=1)
    model = models[0]
    assert model.n_registered == 10
    e = pose_errors(model.R, model.C, model.registered, scene.R, scene.C)
    assert e.mean_position / mean_baseline(scene) < bound
    assert e.mean_rotation < 0.5


@pytest.mark.parametrize("method,layout,bound_px", [("gpsfm", "random", 3.0), ("r4", "line", 6.0), ("vc", "kitti", 6.0)])
def test_noisy_projective_recovery_is_bounded(method, layout, bound_px):
    scene, graph, tracks, cover, avg, models = solve_scene(layout, method, False, n=10, noise=0.5, seed=1)
    assert models[0].n_registered == 10
    assert models[0].mean_reprojection_error() < bound_px


def test_collinear_scene_breaks_rank_6_and_r4_recovers_it():
    # the reference (rank-6) cover throws every collinear triplet away
    with pytest.raises(ReconstructionError):
        solve_scene("line", "gpsfm", False, n=8)
    # forcing the rank-6 recovery on a collinear triplet reproduces F yet gives a wrong third camera
    s = make_scene(SceneOptions(layout="line", n_cameras=3, n_points=300))
    g = measure(s, MeasureOptions(exact=True, calibrated=False))
    N = hartley_normalisers(g.keypoints, g.sizes)
    M = normalise_blocks(PairBlocks(3, g.pairs, g.F), N).triplet_matrices(np.array([[0, 1, 2]]))
    w = np.sort(np.abs(np.linalg.eigvalsh(M[0])))[::-1]
    assert w[4] < 1e-12 * w[0]  # only rank 4: the 6-eigenpair factorisation is undetermined
    P, fit = cameras_general(M)
    assert fit[0] < 1e-9
    Pp = np.linalg.inv(N) @ P[0]
    x, vis = s.project(), s.visible.all(axis=0)
    k = int(vis.sum())
    h = lambda c: np.c_[x[c][vis], np.ones(k)]
    X = triangulate_two(np.repeat(Pp[0][None], k, 0), np.repeat(Pp[1][None], k, 0), h(0), h(1))
    y = X @ Pp[2].T
    assert np.abs(y[:, :2] / y[:, 2:] - x[2][vis]).max() > 10.0
    # R4 recovers the same scene exactly
    scene, graph, tracks, cover, avg, models = solve_scene("line", "r4", False, n=8)
    assert models[0].n_registered == 8 and true_reprojection_error(scene, models[0]) < 1e-6
