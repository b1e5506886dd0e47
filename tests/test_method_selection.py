"""VC keeps collinear runs that the reference cover throws away; `auto` picks R4 or VC."""

import numpy as np
import pytest

from core.evaluate import pose_errors
from core.graph.cover import build_cover
from core.solver import choose_method
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
from tests.helpers import mean_baseline, solve_scene, true_reprojection_error

MIXED = dict(layout="mixed", n=20, points_per_camera=100)


@pytest.mark.parametrize("calibrated,reference", [(True, "gesfm"), (False, "gpsfm")])
def test_reference_cover_loses_the_collinear_run(calibrated, reference):
    s = make_scene(SceneOptions(layout="mixed", n_cameras=20, n_points=2000))
    g = measure(s, MeasureOptions(exact=True, calibrated=calibrated))
    ref = build_cover(g, reference)
    vc = build_cover(g, "vc")
    assert len(ref.covered_images()) < 20  # the start of the run sits in collinear triplets only
    assert len(vc.covered_images()) == 20


@pytest.mark.parametrize("calibrated", [True, False])
def test_vc_on_a_mixed_scene_is_exact_noise_free(calibrated):
    scene, graph, tracks, cover, avg, models = solve_scene(method="vc", calibrated=calibrated, **MIXED)
    assert len(models) == 1 and models[0].n_registered == 20
    assert avg.virtual is not None and avg.virtual.n > 0
    assert true_reprojection_error(scene, models[0]) < 1e-6
    if calibrated:
        e = pose_errors(models[0].R, models[0].C, models[0].registered, scene.R, scene.C)
        assert e.mean_position / mean_baseline(scene) < 1e-6


def test_vc_on_a_noisy_mixed_scene_registers_everything_with_bounded_error():
    scene, graph, tracks, cover, avg, models = solve_scene(method="vc", calibrated=True, noise=0.5, outliers=0.1,
                                                           seed=2, **MIXED)
    assert models[0].n_registered == 20
    e = pose_errors(models[0].R, models[0].C, models[0].registered, scene.R, scene.C)
    assert e.mean_position / mean_baseline(scene) < 0.25  # before BA; measured 0.02-0.16 on seeds 0-3
    assert e.mean_rotation < 0.5


def test_auto_picks_r4_on_a_straight_uncalibrated_kitti_trajectory_and_vc_on_a_ring():
    s = make_scene(SceneOptions(layout="kitti", n_cameras=12, n_points=1200))  # KITTI 00, frames 0-11: straight
    for calibrated, expected in ((False, "r4"), (True, "vc")):  # calibrated: VC, as accurate and safe on long runs
        g = measure(s, MeasureOptions(noise_px=0.5, calibrated=calibrated))
        method, why = choose_method(g)
        assert method == expected and why["collinear_fraction"] == 1.0 and why["one_line"]
        assert why["baseline_spread_deg"] < 0.2 * why["thresholds"]["baseline_spread_deg"]
    s = make_scene(SceneOptions(layout="ring", n_cameras=12, n_points=800))
    g = measure(s, MeasureOptions(noise_px=0.5, calibrated=True))
    method, why = choose_method(g)
    assert method == "vc" and why["collinear_fraction"] < 0.5
    scene, graph, tracks, cover, avg, models = solve_scene("ring", "vc", True, n=12, noise=0.5)
    n_virtual = 0 if avg.virtual is None else avg.virtual.n
    assert n_virtual <= 0.25 * cover.kept.sum()
    assert models[0].n_registered == 12


@pytest.mark.parametrize("calibrated", [True, False])
def test_auto_does_not_take_a_turning_road_for_one_line(calibrated):
    """KITTI 00 frames 1535-1564: each triplet turns by under 5 degrees, the road by 43 (ground truth)."""
    kitti = dict(kitti_sequence="00", kitti_start=1535)
    s = make_scene(SceneOptions(layout="kitti", n_cameras=30, n_points=1800, **kitti))
    g = measure(s, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=calibrated, max_pairs_per_image=8))
    method, why = choose_method(g)
    assert why["collinear_fraction"] == 1.0  # the triplet test alone would pick R4
    assert method == "vc" and why["baseline_spread_deg"] > 2 * why["thresholds"]["baseline_spread_deg"]
    if calibrated:  # R4 registered 22, 19 and 13 of the 30 cameras on seeds 0-2; VC all, within 5 mm
        scene, graph, tracks, cover, avg, models = solve_scene("kitti", "vc", True, n=30, noise=0.5, outliers=0.1,
                                                               points_per_camera=60, **kitti)
        e = pose_errors(models[0].R, models[0].C, models[0].registered, scene.R, scene.C)
        assert models[0].n_registered == 30 and e.mean_position / mean_baseline(scene) < 0.02
