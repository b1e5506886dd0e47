"""Projects reopen on their last result without recomputing; exports write files COLMAP and others read."""

from __future__ import annotations

import json
import time
from pathlib import Path
from dataclasses import replace

import pytest
from PySide6.QtGui import QImage

from app import project as projects
from app_helpers import make_window, pixel_std, wait_until
from core.io import archive
from core.pipeline import RESULT_TYPES, first_stage_to_run

pytestmark = pytest.mark.gui


def test_save_and_reopen_shows_the_last_result_without_recomputing(finished, tmp_path):
    folder = tmp_path / "proj"
    saved = (finished.project_dir, finished.work_dir)
    assert finished.save_project_as(folder)
    finished.project_dir, finished.work_dir = saved
    for name in (projects.PROJECT_FILE, projects.RESULT_FILE, "database.db", "database.db.linea.json"):
        assert (folder / name).is_file(), name
    w = make_window()
    try:
        t0 = time.perf_counter()
        assert w.open_path(folder)
        assert time.perf_counter() - t0 < 10
        assert w.last_record is None and not w.is_running()  # nothing ran
        r = w.result
        assert r is not None and r.method == "vc"
        assert w.graph_view.n_nodes == finished.graph_view.n_nodes
        assert w.cover_view.n_nodes == finished.cover_view.n_nodes
        assert w.scene_view.n_cameras == finished.scene_view.n_cameras
        assert w.input_path == finished.input_path
        assert w.settings.options().method == "vc"
        assert w.project_dir == folder.resolve() and w.work_dir == folder.resolve()
        assert all(row.state == "done" for row in w.progress_panel.rows.values())
        # Run with nothing changed recomputes nothing, and says so (issue 18 item 10)
        assert not w.run() and not w.is_running() and w.result is r
        assert "nothing changed since the last run" in w.log_panel.plain_text()
        # a rerun after changing a collinearity threshold starts at the cover: no matching again
        o = w.settings.options()
        o2 = replace(o, solver=replace(o.solver, cover=replace(o.solver.cover, angle_cos_threshold=0.99)))
        assert first_stage_to_run(r, w.result_path, w.input_path, o2) == "cover"
        assert pixel_std(w.grab_view("cover")) > 4
    finally:
        w.close()


def test_project_from_another_format_keeps_the_settings(themed_app, finished, tmp_path):
    folder = tmp_path / "old"
    projects.save_project(folder, finished.input_path, finished.result.options, finished.result)
    header, result = archive.load(folder / projects.RESULT_FILE, RESULT_TYPES)
    archive.save(folder / projects.RESULT_FILE, result, dict(header, format=99))
    meta = json.loads((folder / projects.PROJECT_FILE).read_text())
    meta["settings"]["frobnicate"] = 3
    (folder / projects.PROJECT_FILE).write_text(json.dumps(meta))
    w = make_window()
    try:
        assert w.open_path(folder)
        assert w.result is None and w.settings.options().method == "vc"
        assert wait_until(lambda: w.message_boxes, 3)
        text = w.message_boxes[-1].text()
        assert "format 99" in text and "frobnicate" in text
        w.message_boxes[-1].done(0)
    finally:
        w.close()


def test_export_colmap_ply_full_and_pngs(finished, tmp_path):
    import pycolmap

    w = finished
    assert w.export_colmap(str(tmp_path / "colmap"))
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert rec.num_reg_images() == 6 and rec.num_points3D() > 100
    assert w.export_ply(str(tmp_path / "points.ply"))
    head = (tmp_path / "points.ply").read_bytes()[:300].decode("ascii", "replace")
    n = sum(len(m.points) for m in w.result.models)
    assert head.startswith("ply") and f"element vertex {n}" in head
    assert w.export_all(str(tmp_path / "out"))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["method"] == "vc" and report["n_registered"] == 6
    assert (tmp_path / "out" / "database.db").is_file()  # the cache travels with the output
    pngs = w.export_pngs(str(tmp_path / "png"), size=(1200, 700))
    assert [p.name for p in pngs] == ["window.png", "graph.png", "cover.png", "scene.png"]
    for p in pngs:
        assert pixel_std(QImage(str(p))) > 4, p
    # issue 18 item 10: each view is rendered itself at the size asked for, not grabbed with its controls
    assert all(QImage(str(p)).size().toTuple() == (1200, 700) for p in pngs[1:])
    # exports never overwrite: a non-empty folder is refused with a message
    assert not w.export_colmap(str(tmp_path / "colmap"))
    assert "not empty" in w.message_boxes[-1].text()
    w.message_boxes[-1].done(0)


def test_menu_actions_reach_their_dialogs(finished, tmp_path):
    """The File menu's actions (as triggered by a click) open their dialog and act on its answer."""
    from unittest import mock

    from PySide6.QtWidgets import QFileDialog

    w = finished
    saved = (w.project_dir, w.work_dir)
    out = tmp_path / "menu-png"
    with (mock.patch("app.main_window.choose_output_folder", return_value=out),
          mock.patch("app.main_window.QInputDialog.getText", return_value=("800x600", True))):
        w.act_export_png.trigger()
    assert QImage(str(out / "cover.png")).size().toTuple() == (800, 600)
    assert sorted(p.name for p in out.iterdir()) == ["cover.png", "graph.png", "scene.png", "window.png"]
    with mock.patch.object(QFileDialog, "getSaveFileName", return_value=(str(tmp_path / "menu.ply"), "")):
        w.act_export_ply.trigger()
    assert (tmp_path / "menu.ply").stat().st_size > 1000
    with (mock.patch("app.main_window.choose_output_folder", return_value=None),  # cancelled dialogs do nothing
          mock.patch.object(QFileDialog, "getExistingDirectory", return_value="")):
        w.act_export_colmap.trigger()
        w.act_open_folder.trigger()
    assert w.input_path == finished.input_path and not w.message_boxes
    w.project_dir, w.work_dir = saved  # the shared window goes back to its session folder


def test_save_as_and_exports_take_a_folder_that_does_not_exist_yet(finished, tmp_path, qtbot):
    """Issue 18 item 2: typing a new folder (two levels deep) in the dialog saves there; nothing is made on cancel."""
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication, QLineEdit

    from app.dialogs.output_folder import OutputFolderDialog

    w = finished
    saved = (w.project_dir, w.work_dir)
    w.project_dir = tmp_path

    def answer(text, accept=True):
        def act():
            d = QApplication.activeModalWidget()
            assert isinstance(d, OutputFolderDialog)
            d.findChild(QLineEdit, "fileNameEdit").setText(text)
            assert d._button.isEnabled()  # Qt's own dialog greys it out for a name it does not know
            d.accept() if accept else d.reject()
        QTimer.singleShot(50, act)

    answer("new/project")
    assert w.save_project_as()
    assert projects.is_project(tmp_path / "new" / "project")
    w.project_dir = tmp_path
    answer(str(tmp_path / "colmap" / "model"))
    assert w.export_colmap()
    assert (tmp_path / "colmap" / "model" / "images.bin").exists()
    answer("never", accept=False)
    assert not w.export_all() and not (tmp_path / "never").exists()
    w.project_dir, w.work_dir = saved


def test_output_folder_dialog_opens_a_typed_folder_that_ends_in_a_separator(themed_app, tmp_path):
    from PySide6.QtWidgets import QLineEdit

    from app.dialogs.output_folder import OutputFolderDialog

    (tmp_path / "inside").mkdir()
    (tmp_path / "a.txt").write_text("x")
    d = OutputFolderDialog(None, "test", tmp_path)
    edit = d.findChild(QLineEdit, "fileNameEdit")
    edit.setText("inside/")
    d.accept()
    assert d.result() == 0 and d.chosen is None and Path(d.directory().absolutePath()) == tmp_path / "inside"
    edit.setText(str(tmp_path / "a.txt"))  # a file is not a folder
    assert not d._button.isEnabled()
    edit.setText("")  # nothing typed: the folder shown
    d.accept()
    assert d.chosen == tmp_path / "inside"


def test_quitting_with_an_unsaved_result_asks_first(themed_app, sample6, tmp_path):
    """Issue 18 item 10: Cancel keeps the window, Save saves a project and then quits."""
    from unittest import mock

    from PySide6.QtWidgets import QMessageBox

    from tests.helpers import synthetic_result

    w = make_window()
    try:
        assert w.open_path(sample6)
        w._show_result(synthetic_result())
        w.ask_before_closing, w.unsaved = True, True

        def ask():
            w.close()
            assert wait_until(lambda: any(b.windowTitle() == "Unsaved result" for b in w.message_boxes), 3)
            return next(b for b in w.message_boxes if b.windowTitle() == "Unsaved result")

        ask().button(QMessageBox.Cancel).click()
        assert w.isVisible() and w.unsaved
        with mock.patch("app.main_window.choose_output_folder", return_value=tmp_path / "kept"):
            ask().button(QMessageBox.Save).click()
        assert projects.is_project(tmp_path / "kept") and not w.unsaved
        assert wait_until(lambda: not w.isVisible(), 3)
    finally:
        w.ask_before_closing = False
        w.close()


def test_help_has_a_guide_and_the_shortcuts(finished):
    w = finished
    w.shortcuts()
    assert wait_until(lambda: w.message_boxes, 2)
    text = w.message_boxes[-1].text()
    w.message_boxes[-1].done(0)
    for key, what in (("Ctrl+R", "Run"), ("Ctrl+S", "Save"), ("F1", "Quick guide"), ("Ctrl+1", "Maximise viewing graph")):
        assert f"{key}\t{what}" in text, text
    w.act_guide.trigger()
    assert wait_until(lambda: w.message_boxes, 2)
    assert "Run (Ctrl+R)" in w.message_boxes[-1].text()
    w.message_boxes[-1].done(0)
