"""The main window on real data: a full run in worker threads, non-empty views, a live window.

Screenshots of each view go to the test's temporary folder and must not be
blank (pixel variance), not merely exist.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from app_helpers import REPO, pixel_std, wait_until

pytestmark = pytest.mark.gui

BLANK_STD = 4.0  # a one-colour canvas has std ~0; a drawn graph or scene is far above this


def test_full_run_uses_worker_threads(finished):
    rec = finished.last_record
    main = threading.main_thread().ident
    for stage in ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment"):
        assert stage in rec.thread_ids, f"stage {stage} never ran"
        assert rec.thread_ids[stage] != main, f"stage {stage} ran on the GUI thread"
    r = finished.result
    assert r is not None and r.method == "vc"
    assert r.models[0].n_registered == 6
    assert finished.run_outcome == "done"
    for row in finished.progress_panel.rows.values():
        assert row.state == "done"


def test_views_are_not_empty(finished, tmp_path):
    g, c, s = finished.graph_view, finished.cover_view, finished.scene_view
    graph = finished.result.inputs.graph
    assert g.n_nodes == graph.n_images == 6
    assert g.n_edges == len(graph.pairs) > 0
    assert c.n_nodes == len(finished.result.cover.triplets) > 0
    assert len(c.virtual_nodes) == finished.result.averaged.virtual.n > 0
    assert s.n_cameras == 6 and s.n_points > 100
    for name in ("graph", "cover", "scene"):
        img = finished.grab_view(name)
        path = tmp_path / f"{name}.png"
        assert img.save(str(path)) and path.stat().st_size > 1000
        assert pixel_std(img) > BLANK_STD, f"the {name} view looks blank"
    # the 3D canvas alone (its GL framebuffer), not only the panel around it
    assert pixel_std(s.screenshot_image()) > BLANK_STD
    win = finished.grab_window()
    assert win.save(str(tmp_path / "window.png"))
    assert pixel_std(win) > BLANK_STD


def test_window_stays_responsive_during_every_stage(finished):
    p = finished.probe
    print("longest GUI-thread gap per stage:", {k: round(v, 3) for k, v in p.gaps.items()})
    for stage in ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment"):
        if stage in p.gaps:  # very short stages may finish between two heartbeats
            assert p.gaps[stage] < 0.4, f"the GUI thread was blocked {p.gaps[stage]:.2f} s during {stage}"
    assert {"features", "bundle_adjustment"} <= set(p.stages), p.stages
    for stage, std in p.repaints.items():
        assert std > BLANK_STD, f"no repaint after a resize during {stage}"


def test_stage_name_in_status_bar_and_eta_per_stage(finished):
    p = finished.probe
    joined = " | ".join(p.status_texts)
    assert "Features" in joined and "Matching" in joined and "Bundle adjustment" in joined
    assert "ETA" in joined
    assert "features" in p.etas or "matching" in p.etas  # long stages show an ETA while they run
    assert any(ch.isdigit() for ch in "".join(p.etas.values()))


def test_progress_panel_eta_and_outcomes(themed_app):
    import time

    from app.progress_panel import ProgressPanel

    panel = ProgressPanel()
    panel.start_run()
    panel.stage_started("matching")
    row = panel.rows["matching"]
    row.t0 = time.perf_counter() - 14.0  # 4 s of starting workers, then 10 s for the first half of the pairs
    panel.progress("matching", 0.0, "95 pairs to match")
    assert panel.eta_text("matching") == "14.0 s"  # nothing done yet: no rate, the time so far
    panel.progress("matching", 0.05, "matching 1/20")
    row.first = (time.perf_counter() - 10.0, 0.05)
    panel.progress("matching", 0.5, "matching 10/20")
    assert panel.eta_text("matching") == "ETA 11.1 s"  # the rate since the first pair, not since the start
    panel.progress("matching", 1.0, "building tracks")
    assert panel.eta_text("matching") == "14.0 s"  # all pairs done, the last steps have no ETA: not "ETA 0"
    panel.stage_started("averaging")
    panel.rows["averaging"].t0 = time.perf_counter() - 1.0
    panel.progress("averaging", 0.05, "ADMM iteration 50")
    panel.rows["averaging"].first = (time.perf_counter() - 1.0, 0.05)
    panel.progress("averaging", 0.25, "ADMM iteration 250")
    assert panel.eta_text("averaging").startswith("≤ ETA")  # iterations against the cap: an upper bound
    panel.stage_finished("matching", 12.3, "95 verified pairs of 105")
    assert panel.rows["matching"].state == "done" and panel.eta_text("matching") == "12.3 s"
    panel.end_run("cancelled")
    assert panel.rows["averaging"].state == "cancelled" and panel.eta_text("averaging") == "cancelled"


def test_log_panel_shows_core_lines_and_highlights_warnings(finished):
    import logging

    text = finished.log_panel.plain_text()
    assert "cover: method vc" in text and "bundle adjustment" in text
    assert "--method" not in text  # the GUI's user set the method in Settings, not on a command line
    assert "calib.txt" in text and "WARN" not in text  # the calibration file beside the images is no warning
    n = finished.log_panel.n_warnings
    logging.getLogger("core.test").warning("a warning from core")
    assert wait_until(lambda: finished.log_panel.n_warnings == n + 1, 2)
    assert "WARN" in finished.log_panel.plain_text()


def test_maximise_each_view(finished, qtbot):
    for name, view in finished.views.items():
        view.panel.max_button.click()
        assert view.isVisible()
        assert all(not v.isVisible() for k, v in finished.views.items() if k != name)
        view.panel.max_button.click()
        assert all(v.isVisible() for v in finished.views.values())


def test_headless_screenshot_command(finished, sample6, tmp_path):
    """`linea FOLDER --run --screenshot OUT.png --exit` exits 0 and writes a non-blank PNG.

    It shares the session's feature cache, so it does not match the images again.
    """
    from PySide6.QtGui import QImage

    out = tmp_path / "window.png"
    three_d = tmp_path / "scene.png"
    insp = tmp_path / "inspector.png"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "app.entry", str(sample6), "--run", "--method", "vc", "--screenshot", str(out),
           "--screenshot-3d", str(three_d), "--screenshot-inspector", str(insp), "--size", "1400x900", "--exit"]
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    for f in (out, three_d, insp):
        img = QImage(str(f))
        assert not img.isNull(), f
        assert pixel_std(img) > BLANK_STD, f
    assert QImage(str(out)).width() == 1400


def test_headless_failure_exits_nonzero(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    p = subprocess.run([sys.executable, "-m", "app.entry", str(empty), "--run", "--exit"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "empty" in p.stderr and "Traceback" not in p.stderr


def test_timings_are_reported(finished):
    t = finished.result.timings
    assert all(np.isfinite(t[k]) for k in ("features", "matching", "cover", "averaging", "recovery",
                                           "bundle_adjustment", "total"))


def test_window_fits_a_1280x800_screen(finished):
    """Issue 18 item 5: at 1280x800 nothing is cut: the window fits, the settings are not under their scroll bar,
    view summaries wrap instead of being cut, and windows open within the screen."""
    from PySide6.QtWidgets import QScrollArea, QWidget

    from app.screen import SHRINK, fit_to_screen

    w = finished
    old = w.size()
    assert w.minimumSizeHint().width() <= int(1280 * SHRINK) and w.minimumSizeHint().height() <= int(800 * SHRINK)
    w.resize(int(1280 * SHRINK), int(800 * SHRINK))
    wait_until(lambda: False, 0.3)
    scroll = w.settings.findChild(QScrollArea)
    bar = scroll.verticalScrollBar()
    assert bar.isVisible()  # the settings are taller than the window: the case that covered them
    assert scroll.widget().width() + bar.width() <= scroll.width()
    assert scroll.widget().width() >= scroll.widget().minimumSizeHint().width()
    for v in w.views.values():
        label = v.panel.subtitle
        assert label.wordWrap() and label.heightForWidth(label.width()) <= label.height() + 1, label.text()
    screen = w.screen().availableGeometry()
    probe = QWidget()
    assert fit_to_screen(probe, 10 * screen.width(), 10 * screen.height()) == (int(screen.width() * SHRINK),
                                                                                int(screen.height() * SHRINK))
    assert fit_to_screen(probe, 300, 200) == (300, 200)
    w.resize(old)
    wait_until(lambda: False, 0.3)
