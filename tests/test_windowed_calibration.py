"""A long uncalibrated input: self-calibrated on windows, then reconstructed calibrated."""

import json
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest

import core.windowed_calibration as wc
from core import pipeline
from core.errors import ReconstructionError
from core.evaluate import pose_errors
from core.geometry import fundamental_from_cameras, projection_from_pose
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
from core.tracks import build_tracks


def window(focal, std=float("nan"), error=None, pp=(0.0, 0.0)):
    return wc.WindowResult(["a", "b"], 2, focal, pp, std, error)


def test_windows_are_averaged_by_their_stds_and_a_window_far_off_its_own_std_is_left_out():
    focal, pp, std, used = wc.combine([window(733.7, 0.025), window(698.9, 0.013, pp=(4.0, -2.0))])
    w = np.array([1 / 0.025 ** 2, 1 / 0.013 ** 2])
    assert focal == pytest.approx((w @ [733.7, 698.9]) / w.sum()) and used.all()
    assert pp == pytest.approx(w[1] / w.sum() * np.array([4.0, -2.0]))
    assert std == pytest.approx(w.sum() ** -0.5)
    # a window 40 % off, however sure of itself, does not move the others; a failed one does not count
    focal, _, _, used = wc.combine([window(700.0, 0.01), window(980.0, 0.01), window(705.0, 0.01),
                                    window(float("nan"), error="registered 2 of its 60 images")])
    assert focal == pytest.approx(702.5) and used.tolist() == [True, False, True, False]


def test_one_window_sure_of_a_wrong_focal_length_does_not_outvote_the_others():
    """The windows of the 1000-camera scale scene (truth 707.09 px): the first, a broken reconstruction that
    left 16 of its cameras out, claimed a std of 0.1 % at 772 px and was the median by weight."""
    focal, _, _, used = wc.combine([window(772.06, 0.00097), window(835.90), window(717.73), window(705.03),
                                    window(714.92)])
    assert used.tolist() == [False, False, True, True, True]
    assert focal == pytest.approx((717.73 + 705.03 + 714.92) / 3)
    # of two, the surer one is the median; the other counts when it lies within its own stds of it
    focal, _, _, used = wc.combine([window(700.0, 0.01), window(800.0, 0.02)])
    assert focal == 700.0 and used.tolist() == [True, False]


def test_no_window_without_a_std_counts_for_more_than_the_floor_allows():
    focal, *_ = wc.combine([window(700.0, 1e-9), window(720.0)])  # 1e-9 is floored, nan is unprofiled
    a, b = 1 / wc.FOCAL_STD_FLOOR ** 2, 1 / wc.FOCAL_STD_UNPROFILED ** 2
    assert focal == pytest.approx((700 * a + 720 * b) / (a + b))


def test_the_report_gives_how_far_the_used_windows_principal_points_disagree():
    windows = [window(700.0, 0.01, pp=(4.0, -2.0)), window(702.0, 0.01, pp=(0.0, 2.0)),
               window(980.0, 0.01, pp=(90.0, 90.0)), window(float("nan"), error="registered 2 of its 60 images")]
    *_, used = wc.combine(windows)
    assert used.tolist() == [True, True, False, False]
    assert wc.principal_point_spread(windows, used) == pytest.approx([np.sqrt(8.0), np.sqrt(8.0)])
    assert np.isnan(wc.principal_point_spread(windows, np.array([True, False, False, False]))).all()


def test_every_window_failed_is_a_clear_error():
    with pytest.raises(ReconstructionError, match="every window.*--focal"):
        wc.combine([window(1.0, error="registered 2 of its 60 images")])


def test_essential_matrices_from_fundamental_ones_are_exact():
    rng = np.random.default_rng(0)
    K = np.array([[[700.0, 0, 310], [0, 700, 240], [0, 0, 1]]] * 2)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R = np.stack([np.eye(3), q * np.sign(np.linalg.det(q))])
    P = projection_from_pose(K, R, np.array([[0.0, 0, 0], [1.0, 0.2, 0.1]]))
    E = wc.essential_from_fundamental(fundamental_from_cameras(P[0], P[1])[None], K[:1], K[1:])[0]
    X = np.c_[rng.uniform(-3, 3, (20, 2)), rng.uniform(4, 9, 20), np.ones(20)]
    h0, h1 = (np.linalg.solve(K[k], P[k] @ X.T).T for k in (0, 1))  # normalised image points, x0^T E x1 = 0
    h0, h1 = h0 / h0[:, 2:], h1 / h1[:, 2:]
    assert np.abs(np.einsum("ki,ij,kj->k", h0, E, h1)).max() < 1e-13
    assert np.linalg.svd(E, compute_uv=False) == pytest.approx([0.5 ** 0.5, 0.5 ** 0.5, 0.0], abs=1e-14)


@pytest.fixture
def small_windows(monkeypatch):
    """Windows of 12 images for inputs of more than 24, so that a test scene stays small."""
    monkeypatch.setattr(wc, "WINDOW_SIZE", 12)
    monkeypatch.setattr(wc, "LONG_INPUT", 24)
    monkeypatch.setattr(wc, "MAX_WINDOWS", 2)


@pytest.mark.slow
def test_a_long_uncalibrated_sequence_is_calibrated_on_windows_and_recovered_exactly(small_windows):
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=30, n_points=2400, seed=2))  # principal point centred
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=2))
    inputs = pipeline.Inputs("tracks", Path("synthetic"), graph, build_tracks(graph), "none")
    two = pipeline.PipelineOptions(method="vc", frontend=replace(pipeline.PipelineOptions().frontend, threads=2))
    r = pipeline.run(inputs.path, two, inputs=inputs)  # the two windows side by side
    info = r.inputs.graph.info["windowed_calibration"]
    # one after the other: the same windows to the last bit (each runs in a process of its own either way)
    o = pipeline.PipelineOptions(method="vc", intrinsics=pipeline.Intrinsics("none"), frontend=two.frontend)
    K, one = wc.calibrate_on_windows(graph, partial(pipeline._window_models, inputs.path, "none", o), 1)
    same = {k: v for k, v in info.items() if k != "calibration_source"}
    assert json.dumps(one) == json.dumps(same) and np.array_equal(K, r.inputs.graph.K)  # json: NaN is NaN
    assert r.calibrated and r.inputs.windowed and r.inputs.tracks is inputs.tracks and len(info["windows"]) == 2
    back = r.inputs.uncalibrated()  # what a rerun from the calibration stage starts from
    assert not back.graph.calibrated and back.calibration_source == "none" and not back.windowed
    assert "windowed_calibration" not in back.graph.info
    assert all(w["images"] == 12 and w["registered"] == 12 and w["error"] is None for w in info["windows"])
    assert info["focal_px"] == pytest.approx(scene.K[0, 0, 0], rel=1e-6)
    assert "self-calibrated on 2 of 2 windows of 12 images" in r.report()["calibration_source"]
    assert "principal point" in r.report()["calibration_source"]
    assert np.all(np.abs(info["principal_point_spread_px"]) < 1e-6)  # exact windows agree
    m = r.models[0]
    assert m.n_registered == 30
    assert np.median(m.K[:, 0, 0]) == pytest.approx(scene.K[0, 0, 0], rel=1e-6)
    e = pose_errors(m.R, m.C, m.registered, scene.R, scene.C)
    assert e.mean_position < 1e-6 * np.linalg.norm(np.ptp(scene.C, axis=0))


def test_a_short_or_calibrated_input_is_not_windowed(small_windows):
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=30, n_points=1200, seed=2))
    g = measure(scene, MeasureOptions(calibrated=True, exact=True, seed=2))
    assert not wc.needs_windows(g)
    g = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=2))
    assert wc.needs_windows(g) and not wc.needs_windows(g.subgraph(np.arange(24)))
    g.sizes[0] = [640, 480]  # images of two sizes: no one K to carry from a window to the rest
    assert not wc.needs_windows(g)


def test_cancel_stops_the_windows_while_they_run(small_windows):
    import multiprocessing
    import time

    from core.errors import Cancelled

    scene = make_scene(SceneOptions(layout="mixed", n_cameras=30, n_points=2400, seed=2))
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=2))
    inputs = pipeline.Inputs("tracks", Path("synthetic"), graph, build_tracks(graph), "none")
    inside = []  # set once a window reports from inside its own run

    def progress(stage, fraction, message=""):
        if stage == "calibration" and fraction > 0:
            inside.append(time.perf_counter())

    with pytest.raises(Cancelled):
        pipeline.run(inputs.path, pipeline.PipelineOptions(method="vc"), progress, cancel=lambda: bool(inside),
                     inputs=inputs)
    assert time.perf_counter() - inside[0] < 5 and not multiprocessing.active_children()


def test_a_short_image_set_under_auto_is_self_calibrated_in_one_piece_then_reconstructed_calibrated():
    """Exact data: the set's own uncalibrated run gives f to 1e-6, and the calibrated run with it the cameras."""
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=12, n_points=1200, seed=2))  # principal point centred
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=2))
    inputs = pipeline.Inputs("images", Path("synthetic"), graph, build_tracks(graph), "none")
    r = pipeline.run(inputs.path, pipeline.PipelineOptions(), inputs=inputs)
    info = r.inputs.graph.info["windowed_calibration"]
    assert r.calibrated and r.inputs.windowed and [w["images"] for w in info["windows"]] == [12]
    assert r.report()["calibration_source"].startswith("self-calibrated in one piece (its own uncalibrated run, "
                                                       "12 of 12 images registered): focal")
    assert info["focal_px"] == pytest.approx(scene.K[0, 0, 0], rel=1e-6)
    m = r.models[0]
    assert m.n_registered == 12 and np.median(m.K[:, 0, 0]) == pytest.approx(scene.K[0, 0, 0], rel=1e-6)
    e = pose_errors(m.R, m.C, m.registered, scene.R, scene.C)
    assert e.mean_position < 1e-6 * np.linalg.norm(np.ptp(scene.C, axis=0))
    # an explicit method, and a track file, keep the paper's uncalibrated path (self-calibrated in BA)
    for o, given in ((pipeline.PipelineOptions(method="vc"), inputs),
                     (pipeline.PipelineOptions(), replace(inputs, kind="tracks"))):
        kept = pipeline.run(inputs.path, o, inputs=given, stop_after="calibration").inputs
        assert not kept.windowed and not kept.graph.calibrated


def test_a_short_set_whose_own_run_fails_the_window_checks_stays_uncalibrated(monkeypatch):
    """Where the first run gives no K to trust (too few cameras, no focal length: a critical motion; the
    checks of `wc._window_result`), the set is reconstructed uncalibrated as before, not failed."""
    def no_window(windows):
        raise ReconstructionError("self-calibration failed on every window of the sequence: no focal length")

    monkeypatch.setattr(wc, "combine", no_window)
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=10, n_points=1000, seed=2))
    graph = measure(scene, MeasureOptions(calibrated=False, exact=True, seed=2))
    inputs = pipeline.Inputs("images", Path("synthetic"), graph, build_tracks(graph), "none")
    kept = pipeline.run(inputs.path, pipeline.PipelineOptions(), inputs=inputs, stop_after="calibration").inputs
    assert not kept.windowed and not kept.graph.calibrated and kept.calibration_source == "none"
