"""Bad input through the GUI ends in a message box, never in a crash or a traceback."""

from __future__ import annotations

import shutil

import pytest
from PySide6.QtCore import QMimeData, QPoint, QPointF, Qt, QUrl
from PySide6.QtGui import QDragEnterEvent, QDropEvent
from PySide6.QtWidgets import QApplication, QMessageBox

from app_helpers import SAMPLE, make_window, wait_until

pytestmark = pytest.mark.gui


@pytest.fixture
def window(themed_app):
    w = make_window()
    yield w
    for b in list(w.message_boxes):
        b.done(0)
    w.close()


def _box(w) -> QMessageBox:
    assert wait_until(lambda: w.message_boxes, 5), "no message box"
    box = w.message_boxes[-1]
    assert wait_until(box.isVisible, 3)
    assert box.icon() in (QMessageBox.Critical, QMessageBox.Warning)
    assert "Traceback" not in box.text()
    return box


def _run_and_wait(w):
    done = []
    w.run_finished.connect(done.append)
    assert w.run()
    assert wait_until(lambda: done, 120)
    return done[0]


def test_empty_folder(window, tmp_path):
    (tmp_path / "empty").mkdir()
    assert not window.open_path(tmp_path / "empty")
    assert "empty" in _box(window).text()
    assert window.input_path is None and window.isVisible()


def test_folder_without_images(window, tmp_path):
    d = tmp_path / "docs"
    d.mkdir()
    (d / "notes.txt").write_text("hello")
    assert not window.open_path(d)
    assert "no JPEG, PNG or TIFF" in _box(window).text()


def test_wrong_file_type(window, tmp_path):
    f = tmp_path / "model.obj"
    f.write_text("v 0 0 0\n")
    assert not window.open_path(f)
    assert "cannot open this type of file" in _box(window).text()


def test_missing_path(window, tmp_path):
    assert not window.open_path(tmp_path / "nope")
    assert "no such file" in _box(window).text()


def test_corrupt_images(window, tmp_path):
    """Two good frames and a corrupt one: core skips the corrupt one (warning), then too few images."""
    d = tmp_path / "corrupt"
    d.mkdir()
    for f in sorted(SAMPLE.glob("*.png"))[:2]:
        shutil.copy2(f, d / f.name)
    (d / "000099.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    assert window.open_path(d)  # it looks like an image folder; decoding happens when running
    assert _run_and_wait(window) == "failed"
    box = _box(window)
    assert box.windowTitle() == "Cannot read the input" and "at least 3" in box.text()
    assert "000099.png" in window.log_panel.plain_text()  # the skipped file is named in the log
    assert window.result is None and window.act_run.isEnabled()


def test_corrupt_database(window, tmp_path):
    f = tmp_path / "broken.db"
    f.write_bytes(b"SQLite format 3\x00" + b"\x00" * 50)
    assert window.open_path(f)
    assert _run_and_wait(window) == "failed"
    _box(window)
    assert window.isVisible() and not window.is_running()


def test_bad_calibration_file(window, tmp_path, sample6):
    bad = tmp_path / "calib.txt"
    bad.write_text("not a calibration\n")
    assert window.open_path(sample6)
    s = window.settings
    s.calib_file.setText(str(bad))
    assert _run_and_wait(window) == "failed"
    assert _box(window).windowTitle() == "Cannot read the input"


def test_incomplete_settings(window, sample6):
    assert window.open_path(sample6)
    window.settings.calib_file.setText("")
    assert not window.run()
    assert "calibration file" in _box(window).text()


def test_run_without_input(window):
    assert not window.run()
    assert "Open an image folder" in _box(window).text()


def _drop(w, path):
    """Drag a file over the window (it must accept the drag) and drop it."""
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(path))])
    enter = QDragEnterEvent(QPoint(50, 50), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier)
    QApplication.sendEvent(w, enter)
    assert enter.isAccepted()
    QApplication.sendEvent(w, QDropEvent(QPointF(50, 50), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier))
    wait_until(lambda: False, 0.2)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # PySide marks QDragEnterEvent(QPoint, ...) deprecated
def test_drop_a_wrong_file_and_then_a_folder(window, tmp_path, sample6):
    f = tmp_path / "photo.gif"
    f.write_bytes(b"GIF89a")
    _drop(window, f)
    _box(window).done(0)
    assert window.input_path is None
    _drop(window, sample6)
    assert wait_until(lambda: window.input_path == sample6.resolve(), 3)
    assert window.settings.calibration_source() == "file"  # calib.txt found in the dropped folder


def test_a_crash_inside_a_stage_is_an_error_dialog_and_the_window_stays_usable(window, tmp_path, monkeypatch):
    """A bug (not bad input) in a worker thread: an "Internal error" box, the details in the log, a usable window."""
    from app_helpers import copy_sample

    from core import pipeline

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug in the cover stage")

    # its own folder: a result left in the shared sample's cache would let later tests skip stages
    assert window.open_path(copy_sample(tmp_path / "own"))
    monkeypatch.setattr(pipeline, "make_cover", broken)
    assert _run_and_wait(window) == "failed"
    box = _box(window)
    assert box.windowTitle() == "Internal error" and "a bug in the cover stage" in box.text()
    assert "ZeroDivisionError" in window.log_panel.plain_text()
    # issue 18 item 8: logged once, and no "last result" spoken of where there is none
    assert sum(level >= 40 and "a bug in the cover stage" in text for level, _, text, _ in window.log_panel.lines) == 1
    assert "last result" not in box.text() and window.stage_label.text() == "Failed"
    box.done(0)
    monkeypatch.undo()
    assert window.act_run.isEnabled() and not window.is_running()
    assert _run_and_wait(window) == "done" and window.result is not None  # and it still works


def test_a_new_folder_does_not_inherit_the_previous_folders_calibration(window, tmp_path, sample6):
    """calib.txt found in one folder describes that camera: opening a folder without one drops it, with a log line."""
    other = tmp_path / "other"
    other.mkdir()
    for f in sorted(sample6.glob("*.png"))[:3]:
        shutil.copy2(f, other / f.name)
    s = window.settings
    assert window.open_path(sample6) and s.calibration_source() == "file"
    assert window.open_path(other)
    assert s.calibration_source() == "auto" and s.calib_file.text() == ""
    assert "calibration file of the previous folder" in window.log_panel.plain_text()
    assert window.open_path(sample6) and s.calibration_source() == "file"  # found again
    chosen = tmp_path / "K.txt"
    chosen.write_text("700 0 600\n0 700 180\n0 0 1\n")
    s.calib_file.setText(str(chosen))  # the user's own choice stays, with a warning
    assert window.open_path(other)
    assert s.calibration_source() == "file" and s.calib_file.text() == str(chosen)
    assert "still using the calibration file chosen before" in window.log_panel.plain_text()


def test_with_a_folder_open_the_graph_says_to_press_run(window, sample6):
    assert window.graph_view.canvas.placeholder.endswith("Open an image folder and press Run.")
    assert window.open_path(sample6)
    assert window.graph_view.canvas.placeholder.endswith(f"{sample6.name} is open: press Run.")


def test_status_and_warning_count_belong_to_the_input_that_is_open(window, tmp_path, sample6):
    """Issue 18 item 8: a new folder starts with "Ready" and no warnings counted; About is not a warning."""
    other = tmp_path / "other"
    other.mkdir()
    for f in sorted(sample6.glob("*.png"))[:3]:
        shutil.copy2(f, other / f.name)
    assert window.open_path(sample6)
    window.stage_label.setText("Failed")  # as a failed run leaves it
    import logging
    logging.getLogger("core").warning("a warning about the first folder")
    assert wait_until(lambda: window.log_panel.n_warnings >= 1, 2)
    assert window.open_path(other)
    assert window.stage_label.text() == "Ready" and window.log_panel.n_warnings == 0
    assert "a warning about the first folder" in window.log_panel.plain_text()  # the history stays
    window.about()
    assert wait_until(lambda: window.message_boxes, 2)
    window.message_boxes[-1].done(0)
    assert window.log_panel.n_warnings == 0 and window.log_panel.n_errors == 0
