"""Cancel in every stage (features, matching, cover, averaging, recovery, bundle adjustment): the window
is idle at once, the last result stays shown, the worker stops within about a second, nothing is left
behind in the project folder, and the app stays usable.
"""

from __future__ import annotations

import multiprocessing
import time

import numpy as np
import pytest
import shiboken6

from app_helpers import copy_sample, make_window, wait_until

pytestmark = pytest.mark.gui


def _stopped(thread) -> bool:
    """The worker thread is done: finished, or already deleted (deleteLater once it finished)."""
    return not shiboken6.isValid(thread) or thread.isFinished()


def _children_gone(timeout=3.0) -> bool:
    return wait_until(lambda: not multiprocessing.active_children(), timeout)


@pytest.fixture
def own_window(themed_app, finished, tmp_path):
    """A second window on a copy of the sample, its cache seeded from the session run (so it starts quickly)."""
    from app import project

    folder = copy_sample(tmp_path / "kitti06-6")
    project.copy_cache(project.session_folder(finished.input_path), project.session_folder(folder))
    w = make_window()
    assert w.open_path(folder)
    w.settings.method.setCurrentIndex(w.settings.method.findData("vc"))
    done = []
    w.run_finished.connect(done.append)
    assert w.run() and wait_until(lambda: done, 180) and done == ["done"], w.last_error
    w.outcomes = done
    yield w
    w.close()


def _run_and_wait_for(w, stage, min_fraction=0.0, timeout=120):
    assert w.run()
    row = w.progress_panel.rows[stage]
    ok = wait_until(lambda: row.state == "running" and row.fraction >= min_fraction or not w.is_running(), timeout)
    assert ok and w.is_running(), f"the run never reached {stage} (outcome {w.run_outcome}, {w.last_error})"


def test_cancel_during_matching_keeps_the_old_result(own_window):
    w = own_window
    old = w.result
    old_nodes, old_cams = w.graph_view.n_nodes, w.scene_view.n_cameras
    # a new matching threshold changes the pair fingerprint: every pair is matched again (features stay cached)
    w.settings.min_inliers.setValue(w.settings.min_inliers.value() + 1)
    _run_and_wait_for(w, "matching", min_fraction=0.05)
    thread = w.thread
    t0 = time.perf_counter()
    w.cancel()
    idle_s = time.perf_counter() - t0
    assert not w.is_running() and w.act_run.isEnabled() and not w.act_cancel.isEnabled()
    assert idle_s < 1.0
    assert w.run_outcome == "cancelled"
    assert w.progress_panel.rows["matching"].state == "cancelled"
    assert wait_until(lambda: _stopped(thread), 5.0), "the worker did not stop"
    stop_s = time.perf_counter() - t0
    print(f"cancel during matching: window idle after {idle_s * 1000:.0f} ms, worker stopped after {stop_s:.2f} s")
    assert stop_s < 2.0
    # the old result is intact and still shown
    assert w.result is old
    assert w.graph_view.result is old and w.cover_view.result is old and w.scene_view.result is old
    assert (w.graph_view.n_nodes, w.scene_view.n_cameras) == (old_nodes, old_cams)
    assert _children_gone()
    # and the app is usable: the views still answer, and a new run completes
    w.selection.select_camera(1)
    assert w.graph_view.nodes[1].state == "selected"
    w.outcomes.clear()
    assert w.run() and wait_until(lambda: w.outcomes, 180)
    assert w.outcomes == ["done"] and w.result is not old
    assert w.result.options.frontend.min_inliers == w.settings.min_inliers.value()


def test_cancel_terminates_the_bundle_adjustment_process(own_window):
    w = own_window
    w.settings.ba.setChecked(False)  # a quick run from the refinement stage, with BA off
    w.outcomes.clear()
    assert w.run() and wait_until(lambda: w.outcomes, 60) and w.outcomes == ["done"]
    assert w.last_record.reused == ["features", "matching", "calibration", "cover", "averaging", "recovery"]
    old = w.result
    w.settings.ba.setChecked(True)  # now only BA runs: in its child process
    _run_and_wait_for(w, "bundle_adjustment")
    wait_until(lambda: bool(multiprocessing.active_children()), 10)
    thread = w.thread
    t0 = time.perf_counter()
    w.cancel()
    assert not w.is_running() and time.perf_counter() - t0 < 1.0
    # a finished thread is deleted (deleteLater), so a dead wrapper also means finished
    assert wait_until(lambda: _stopped(thread), 3.0)
    assert time.perf_counter() - t0 < 1.5
    assert _children_gone(2.0), "the BA process still runs"
    assert w.result is old


def test_subprocess_refine_cancels_within_a_second(finished):
    from core.errors import Cancelled

    from app.subprocess_stage import refine_in_subprocess

    r = finished.result
    t0 = time.perf_counter()
    with pytest.raises(Cancelled):  # cancelled from the first poll on: the child is stopped while it starts
        refine_in_subprocess(r.models_before_ba, r.options, cancel=lambda: True)
    assert time.perf_counter() - t0 < 1.0
    assert _children_gone(2.0)


def test_subprocess_refine_gives_the_in_process_answer(finished):
    from core.pipeline import refine

    from app.subprocess_stage import refine_in_subprocess

    r = finished.result
    got, _ = refine_in_subprocess(r.models_before_ba, r.options)
    want, _ = refine(r.models_before_ba, r.options)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert np.array_equal(a.registered, b.registered)
        assert abs(a.mean_reprojection_error() - b.mean_reprojection_error()) < 1e-3


def _files(folder) -> dict:
    from pathlib import Path

    return {p.relative_to(folder): p.stat().st_size for p in Path(folder).rglob("*") if p.is_file()}


@pytest.mark.parametrize("stage,change", [
    ("cover", lambda s: s.method.setCurrentIndex(s.method.findData("r4"))),  # a new method: from the cover on
    ("averaging", lambda s: s.seed.setValue(s.seed.value() + 1)),  # a new seed: from averaging on
    ("recovery", lambda s: s.seed.setValue(s.seed.value() + 2)),
])
def test_cancel_as_each_solver_stage_starts(own_window, stage, change):
    """Cancelled the moment `stage` starts (not after a delay: these stages take well under a second on the
    sample): the run ends cancelled, the shown result and the project folder stay as they were, and a
    new run completes."""
    w = own_window
    old, before = w.result, _files(w.work_dir)
    change(w.settings)
    original = w._on_stage_started

    def cancel_at(name):
        original(name)
        if name == stage and w.thread is not None:
            w.cancel()

    w._on_stage_started = cancel_at  # run() connects the worker to this attribute
    try:
        assert w.run()
        thread = w.thread
        assert wait_until(lambda: w.run_outcome, 60), f"the run never reached {stage}"
    finally:
        w._on_stage_started = original
    assert w.run_outcome == "cancelled" and not w.is_running()
    assert wait_until(lambda: _stopped(thread), 5.0), "the worker did not stop"
    assert w.result is old and w.scene_view.result is old
    assert _files(w.work_dir) == before  # nothing half-written, nothing left behind
    assert _children_gone()
    w.outcomes.clear()
    assert w.run() and wait_until(lambda: w.outcomes, 180) and w.outcomes == ["done"], w.last_error
    assert w.result is not old


def test_cancel_as_feature_extraction_starts(themed_app, tmp_path):
    """A folder never seen before: cancelled as features start, no result, no cache, and the app runs again."""
    folder = copy_sample(tmp_path / "fresh")
    w = make_window()
    try:
        assert w.open_path(folder)
        original = w._on_stage_started

        def cancel_at(name):
            original(name)
            if name == "features" and w.thread is not None:
                w.cancel()

        w._on_stage_started = cancel_at
        assert w.run()
        thread = w.thread
        assert wait_until(lambda: w.run_outcome, 60)
        w._on_stage_started = original
        assert w.run_outcome == "cancelled" and w.result is None
        assert wait_until(lambda: _stopped(thread), 10.0), "the worker did not stop"
        assert _children_gone(5.0)
        assert not [f for f in _files(w.work_dir) if f.suffix in (".db", ".tmp", ".part") or f.name.startswith(".")]
        done = []
        w.run_finished.connect(done.append)
        assert w.run() and wait_until(lambda: done, 180) and done == ["done"], w.last_error
    finally:
        w.close()
