"""Linea's main window: open, set up, run (on a worker thread), inspect the three linked views, export.

Layout: settings on the left; the viewing graph, the triplet cover and the
3D result side by side in splitters (each can be maximised); a progress bar
per stage and the live log at the bottom; the running stage in the status
bar. All pipeline work runs on a `PipelineThread`; this class only reacts to
its signals, so the window repaints and resizes during every stage.

The command line that opens it (`linea [PATH] ...`) is `app/launcher.py`.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from PySide6.QtCore import QRectF, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QColor, QImage, QKeySequence, QPainter
from PySide6.QtWidgets import (QApplication, QDockWidget, QFileDialog, QInputDialog, QLabel, QMainWindow, QMessageBox,
                               QSizePolicy, QSplitter, QToolButton, QVBoxLayout, QWidget)

from core import __version__
from core.errors import InputError
from core.io.output import reprojection_summary
from core.pipeline import CACHE_FILES, IMAGE_SUFFIXES, STAGE_TABLE, PipelineOptions, first_stage_to_run

from . import project as projects
from . import style
from .dialogs.output_folder import choose_output_folder
from .icons import qicon
from .log_panel import LogPanel
from .progress_panel import LABELS, ProgressPanel, format_seconds
from .scene_build import render_png
from .screen import fit_to_screen
from .selection import Selection
from .settings_panel import SettingsPanel
from .workers import PipelineThread, RunRequest, preload

log = logging.getLogger("app")

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "resources" / "samples" / "kitti06"
INPUT_FILE_SUFFIXES = (".db", ".mat")


GUIDE = """1. Open a folder of images (File > Open folder, or drop it on the window). A calibration file beside \
the images (calib.txt, K.txt, cameras.txt) is used; otherwise the EXIF focal length, or self-calibration.
2. Check the settings on the left (each has a tooltip) and press Run (Ctrl+R). Every stage shows its progress; \
Cancel (Esc) stops it and keeps the last result.
3. Read the result in the three views: the viewing graph (images and verified pairs), the triplet cover (orange: \
collinear triplets, violet diamonds: virtual cameras) and the 3D result. A click in one view selects in all three.
4. Click a triplet to open the inspector: why it is collinear, its epipoles and 3-view match, and what its virtual \
camera changed. Click a pair in the graph for its matches.
5. Save the project (Ctrl+S) to reopen it without recomputing, and export the COLMAP model, a PLY or the full \
output folder (File > Export)."""


class MainWindow(QMainWindow):
    """The application window. `headless=True` reports errors on stderr instead of message boxes."""

    run_finished = Signal(str)  # "done" | "cancelled" | "failed": for scripts and tests

    def __init__(self, headless: bool = False, ba_in_subprocess: bool = True):
        super().__init__()
        self.headless = headless
        self.ask_before_closing = not headless  # an unsaved result: ask before it is lost (tests turn it off)
        self.unsaved = False  # a result from a run that is in no project yet
        self.ba_in_subprocess = ba_in_subprocess
        self.setWindowTitle("Linea")
        self.setWindowIcon(qicon("app"))
        self.setAcceptDrops(True)
        fit_to_screen(self, 1600, 1000)

        self.selection = Selection(self)
        self.input_path: Path | None = None
        self.project_dir: Path | None = None
        self.work_dir: Path | None = None
        self.result = None
        self.result_path: Path | None = None
        self.thread: PipelineThread | None = None
        self.zombies: list[PipelineThread] = []
        self._queued: RunRequest | None = None
        self.last_error: tuple[str, str] | None = None
        self.message_boxes: list[QMessageBox] = []
        self.run_outcome = ""
        self.last_record = None

        from .views.cover_view import CoverView
        from .views.graph_view import GraphView
        from .views.scene_view import SceneView

        self.graph_view = GraphView(self.selection)
        self.cover_view = CoverView(self.selection)
        self.scene_view = SceneView(self.selection)
        self.views = {"graph": self.graph_view, "cover": self.cover_view, "scene": self.scene_view}
        self.splitter = QSplitter(Qt.Horizontal)
        self.splitter.setChildrenCollapsible(False)
        self.splitter.setHandleWidth(3)
        for v in self.views.values():
            self.splitter.addWidget(v)
        self.splitter.setStretchFactor(0, 10)
        self.splitter.setStretchFactor(1, 10)
        self.splitter.setStretchFactor(2, 13)
        for name, v in self.views.items():
            v.panel.maximise_toggled.connect(lambda on, name=name: self.maximise_view(name if on else None))
        self.graph_view.pair_clicked.connect(self.open_match_viewer)
        self.cover_view.triplet_clicked.connect(self.open_inspector)
        self.selection.changed.connect(self._selection_status)
        self.setCentralWidget(self.splitter)

        self.settings = SettingsPanel()
        self.settings.changed.connect(self._settings_changed)
        dock = QDockWidget("Settings", self)
        dock.setObjectName("settingsDock")
        dock.setWidget(self.settings)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetClosable)
        dock.setMinimumWidth(275)
        self.addDockWidget(Qt.LeftDockWidgetArea, dock)
        self.settings_dock = dock

        self.progress_panel = ProgressPanel()
        self.log_panel = LogPanel()
        self.log_handler = self.log_panel.install()
        bottom = QWidget()
        bl = QVBoxLayout(bottom)
        bl.setContentsMargins(0, 0, 0, 0)
        bl.setSpacing(0)
        bl.addWidget(self.progress_panel)
        bl.addWidget(self.log_panel, 1)
        dock = QDockWidget("Progress and log", self)
        dock.setObjectName("logDock")
        dock.setWidget(bottom)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetClosable)
        self.addDockWidget(Qt.BottomDockWidgetArea, dock)
        self.resizeDocks([dock], [200], Qt.Vertical)
        self.log_dock = dock

        self.stage_label = QLabel("Ready")
        self.stage_label.setObjectName("stageName")
        self.input_label = QLabel("")
        self.input_label.setObjectName("muted")
        self.statusBar().addWidget(self.stage_label)
        self.statusBar().addPermanentWidget(self.input_label)
        self._status_timer = QTimer(self, interval=250)
        self._status_timer.timeout.connect(self._update_stage_status)

        self.match_viewer = None
        self.inspector = None
        preload()
        self._make_actions()
        self._set_running(False)
        self._update_title()
        log.info("Linea %s ready. Open an image folder, a COLMAP database, a track file or a project.", __version__)

    # ------------------------------------------------------------------ actions, menus, toolbar
    def _make_actions(self):
        def act(text, slot, shortcut=None, icon=None, tip=""):
            a = QAction(text, self)
            if icon:
                a.setIcon(qicon(icon))
            if shortcut:
                a.setShortcut(QKeySequence(shortcut))
            a.setToolTip(tip or text)
            a.setStatusTip(tip or text)
            a.triggered.connect(lambda *_: slot())  # not slot(checked): several slots take optional arguments
            return a

        self.act_open_folder = act("Open folder…", self.choose_folder, "Ctrl+O", "open-folder",
                                   "Open a folder of images (JPEG, PNG, TIFF) or a saved project folder")
        self.act_open_file = act("Open file…", self.choose_file, "Ctrl+Shift+O", "open-file",
                                 "Open a COLMAP database (.db) with keypoints and matches, or a track file (.mat)")
        self.act_open_project = act("Open project…", self.choose_project, None, None, "Open a saved Linea project folder")
        self.act_sample = act("Sample", self.open_sample, None, "sample",
                              "Open the bundled KITTI sample (15 frames of a drive, with calibration)")
        self.act_save = act("Save", self.save_project, "Ctrl+S", "save",
                            "Save settings, the last result and the feature cache in the project folder")
        self.act_save_as = act("Save project as…", self.save_project_as, "Ctrl+Shift+S", None,
                               "Save the project into a new folder")
        self.act_run = act("Run", self.run, "Ctrl+R", "run", "Run the pipeline (only the stages whose settings changed)")
        self.act_cancel = act("Cancel", self.cancel, "Esc", "stop", "Stop the running stage; the last result stays")
        self.act_export_colmap = act("COLMAP model…", self.export_colmap, None, None,
                                     "Write cameras.bin, images.bin and points3D.bin into a new folder")
        self.act_export_ply = act("Point cloud (PLY)…", self.export_ply, None, None, "Write the coloured points as binary PLY")
        self.act_export_all = act("Full output folder…", self.export_all, None, None,
                                  "Write what `linea reconstruct` writes: report.json, cameras.json, points.ply, sparse/")
        self.act_export_png = act("PNG of each view…", self.export_pngs, None, None,
                                  "Save a PNG of the window and of each of the three views")
        self.act_quit = act("Quit", self.close, "Ctrl+Q")
        self.act_reset_view = act("Reset view", self.scene_view.reset_view, "Ctrl+0", "reset-view",
                                  "Look along the camera path again")
        self.act_about = act("About Linea", self.about)
        self.act_guide = act("Quick guide", self.guide, "F1", None, "What to do, step by step, and where to look")
        self.act_shortcuts = act("Keyboard shortcuts", self.shortcuts, None, None, "Every shortcut of the window")

        mb = self.menuBar()
        m = mb.addMenu("&File")
        for a in (self.act_open_folder, self.act_open_file, self.act_open_project, self.act_sample):
            m.addAction(a)
        m.addSeparator()
        m.addAction(self.act_save)
        m.addAction(self.act_save_as)
        m.addSeparator()
        self.export_menu = m.addMenu(qicon("export"), "Export")
        for a in (self.act_export_colmap, self.act_export_ply, self.act_export_all, self.act_export_png):
            self.export_menu.addAction(a)
        m.addSeparator()
        m.addAction(self.act_quit)
        m = mb.addMenu("&Run")
        m.addAction(self.act_run)
        m.addAction(self.act_cancel)
        m = mb.addMenu("&View")
        self.act_max = {}
        for key, label, sc in (("graph", "Viewing graph", "Ctrl+1"), ("cover", "Triplet cover", "Ctrl+2"),
                               ("scene", "3D result", "Ctrl+3")):
            a = QAction(f"Maximise {label.lower()}", self, checkable=True)
            a.setShortcut(QKeySequence(sc))
            a.triggered.connect(lambda on, key=key: self.maximise_view(key if on else None))
            self.act_max[key] = a
            m.addAction(a)
        a = QAction("Show all three views", self)
        a.setShortcut(QKeySequence("Ctrl+4"))
        a.triggered.connect(lambda: self.maximise_view(None))
        m.addAction(a)
        m.addSeparator()
        m.addAction(self.act_reset_view)
        m.addAction(self.settings_dock.toggleViewAction())
        m.addAction(self.log_dock.toggleViewAction())
        m = mb.addMenu("&Help")
        m.addAction(self.act_guide)
        m.addAction(self.act_shortcuts)
        m.addSeparator()
        m.addAction(self.act_about)

        tb = self.addToolBar("Main")
        tb.setObjectName("mainToolbar")
        tb.setMovable(False)
        tb.setToolButtonStyle(Qt.ToolButtonTextBesideIcon)
        for a in (self.act_open_folder, self.act_open_file, self.act_save):
            tb.addAction(a)
        tb.addSeparator()
        tb.addAction(self.act_run)
        tb.widgetForAction(self.act_run).setObjectName("runButton")
        tb.addAction(self.act_cancel)
        tb.addSeparator()
        exp = QToolButton()
        exp.setText("Export")
        exp.setIcon(qicon("export"))
        exp.setToolButtonStyle(Qt.ToolButtonTextBesideIcon)
        exp.setPopupMode(QToolButton.InstantPopup)
        exp.setMenu(self.export_menu)
        exp.setToolTip("Export the result: COLMAP model, PLY, full output folder, or PNGs of the views")
        self.export_button = exp
        tb.addWidget(exp)
        tb.addAction(self.act_reset_view)
        spacer = QWidget()
        spacer.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Preferred)
        tb.addWidget(spacer)
        tb.addAction(self.act_sample)

    # ------------------------------------------------------------------ messages
    def show_message(self, title: str, text: str, icon=QMessageBox.Critical,
                     already_logged: bool = False) -> QMessageBox | None:
        """A window-modal message box that does not block the event loop (or stderr when headless).

        Its text goes to the log too, at the level of its icon (an information box such as About
        at debug level), unless the log has it already (a run's failure, logged by its worker).
        """
        if not already_logged:
            level = {QMessageBox.Critical: logging.ERROR, QMessageBox.Warning: logging.WARNING}.get(icon, logging.DEBUG)
            log.log(level, "%s: %s", title, text)
        if self.headless:
            print(f"linea: {title}: {text}", file=sys.stderr)
            return None
        return self._open_box(QMessageBox(icon, title, text, QMessageBox.Ok, self))

    def _open_box(self, box: QMessageBox) -> QMessageBox:
        """Open `box` window-modal, without blocking the event loop, listed in message_boxes while it is open."""
        box.setWindowModality(Qt.WindowModal)
        box.setAttribute(Qt.WA_DeleteOnClose)
        self.message_boxes.append(box)
        box.finished.connect(lambda _=None, b=box: self.message_boxes.remove(b) if b in self.message_boxes else None)
        box.open()
        return box

    def error(self, title: str, text: str, already_logged: bool = False) -> None:
        self.last_error = (title, text)
        self.show_message(title, text, QMessageBox.Critical, already_logged)

    # ------------------------------------------------------------------ opening
    def choose_folder(self):
        d = QFileDialog.getExistingDirectory(self, "Open image folder or project", str(self.input_path or Path.home()))
        if d:
            self.open_path(d)

    def choose_file(self):
        f, _ = QFileDialog.getOpenFileName(self, "Open COLMAP database or track file", str(self.input_path or Path.home()),
                                           "COLMAP database or track file (*.db *.mat);;All files (*)")
        if f:
            self.open_path(f)

    def choose_project(self):
        d = QFileDialog.getExistingDirectory(self, "Open Linea project", str(self.project_dir or Path.home()))
        if d:
            self.open_path(d)

    def open_sample(self):
        if not SAMPLE.is_dir():
            self.error("Sample not found", f"The bundled sample is not installed here ({SAMPLE}).")
            return
        self.open_path(SAMPLE)

    def open_path(self, path: str | Path) -> bool:
        """Open an image folder, a .db or .mat file, or a project folder. Bad input: a message box, no change."""
        if self.is_running():
            self.error("Busy", "Cancel the running reconstruction before opening something else.")
            return False
        path = Path(path).expanduser()
        try:
            kind = self._check_input(path)
        except InputError as e:
            self.error("Cannot open this input", str(e))
            return False
        if kind == "project":
            return self.load_project(path)
        self._set_input(path, project_dir=None)
        dropped = self.settings.forget_suggested_calibration()
        if dropped is not None:
            log.info("no longer using %s, the calibration file of the previous folder", dropped)
        found = self.settings.suggest_calibration(self.input_path)
        if found is not None:
            log.info("using the calibration file found in the folder: %s (change it in Settings)", found)
        elif self.settings.calibration_source() == "file":
            log.warning("still using the calibration file chosen before, %s: check that it fits these images",
                        self.settings.calib_file.text().strip())
        log.info("opened %s %s", {"images": "image folder", "database": "COLMAP database", "tracks": "track file"}[kind], path)
        return True

    @staticmethod
    def _check_input(path: Path) -> str:
        """A quick check at open time; the thorough one (every image decoded) happens when running."""
        if not path.exists():
            raise InputError(f"{path}: no such file or folder")
        if path.is_dir():
            if projects.is_project(path):
                return "project"
            try:
                files = [p for p in path.iterdir() if p.is_file()]
            except OSError as e:
                raise InputError(f"{path}: cannot list this folder ({e.strerror or e})") from None
            if not any(p.suffix.lower() in IMAGE_SUFFIXES for p in files):
                what = "is empty" if not files else "holds no JPEG, PNG or TIFF image"
                raise InputError(f"{path}: this folder {what}. Open a folder of images, a COLMAP database (.db), "
                                 "a track file (.mat) or a Linea project.")
            return "images"
        if path.suffix.lower() == ".db":
            return "database"
        if path.suffix.lower() == ".mat":
            return "tracks"
        raise InputError(f"{path.name}: Linea cannot open this type of file. Open a folder of images, a COLMAP "
                         "database (.db), a track file (.mat) or a Linea project folder.")

    def _fresh_status(self) -> None:
        """A new input: "Ready", and warnings counted from now on (the log keeps its lines)."""
        self.log_panel.reset_counts()
        self.stage_label.setText("Ready")

    def _set_input(self, path: Path, project_dir: Path | None):
        self.input_path = path.resolve()
        self.project_dir = project_dir
        self.work_dir = project_dir if project_dir is not None else projects.session_folder(self.input_path)
        if self.result is not None and self.result_path != self.input_path:
            self._show_result(None)
        self.graph_view.canvas.set_placeholder(f"Viewing graph\n\n{path.name} is open: press Run.")
        self.progress_panel.reset()
        self._fresh_status()
        self._set_running(False)
        self._update_title()

    # ------------------------------------------------------------------ running
    def is_running(self) -> bool:
        """A run is going (or queued behind a cancelled one that is still stopping)."""
        return self.thread is not None or self._queued is not None

    def run(self) -> bool:
        """Start a run on the current input with the current settings (on a worker thread)."""
        if self.is_running():
            return False
        if self.input_path is None:
            self.error("Nothing to run", "Open an image folder, a COLMAP database, a track file or a project first.")
            return False
        try:
            options = self.settings.options()
        except (InputError, ValueError) as e:
            self.error("Check the settings", str(e))
            return False
        start = first_stage_to_run(self.result, self.result_path, self.input_path, options)
        if start is None:
            log.info("nothing changed since the last run: the result shown is up to date")
            self.statusBar().showMessage("Nothing changed since the last run: the result shown is up to date", 6000)
            return False
        self.work_dir.mkdir(parents=True, exist_ok=True)
        req = RunRequest(self.input_path, options, self.work_dir / CACHE_FILES[0],
                         self.result if start != "input" else None, start, self.ba_in_subprocess)
        self.last_error = None
        self.run_outcome = ""
        self.progress_panel.start_run()
        self._set_running(True)
        if start != "input":
            log.info("run: starting at %s (earlier stages unchanged since the last run)",
                     LABELS[_progress_name(start)].lower())
        if self.zombies:  # the cancelled run still winds down (it may be writing the cache): start after it
            self._queued = req
            self.stage_label.setText("Waiting for the cancelled run to stop…")
            return True
        self._start(req)
        return True

    def _start(self, req: RunRequest):
        self._queued = None
        t = PipelineThread(req, self)
        t.progress.connect(self._on_progress)
        t.stage_started.connect(self._on_stage_started)
        t.stage_finished.connect(self._on_stage_finished)
        t.stage_reused.connect(self._on_stage_reused)
        t.succeeded.connect(self._on_succeeded)
        t.failed.connect(self._on_failed)
        t.cancelled.connect(self._on_cancelled)
        t.finished.connect(self._on_thread_finished)
        self.thread = t
        self.last_record = t.record  # which thread ran which stage, for the status and the tests
        self._run_t0 = time.perf_counter()
        t.start()

    def cancel(self) -> None:
        """Stop the run now: the window is idle at once, the last result untouched; the thread winds down."""
        t = self.thread
        if self._queued is not None and t is None:
            self._queued = None
            self._end_run("cancelled")
            return
        if t is None:
            return
        t.cancel()
        self.thread = None
        self.zombies.append(t)
        self._end_run("cancelled")
        log.info("cancelled")

    def _is_current(self) -> bool:
        return self.sender() is not None and self.sender() is self.thread

    def _on_progress(self, stage, fraction, message):
        if self._is_current():
            self.progress_panel.progress(stage, fraction, message)

    def _on_stage_started(self, stage):
        if self._is_current():
            self.progress_panel.stage_started(stage)
            self._update_stage_status()

    def _on_stage_finished(self, stage, seconds, summary):
        if self._is_current():
            self.progress_panel.stage_finished(stage, seconds, summary)
            if summary:
                log.debug("%s done in %s: %s", stage, format_seconds(seconds), summary)

    def _on_stage_reused(self, stage, why):
        if self._is_current():
            self.progress_panel.stage_reused(stage, why)

    def _on_succeeded(self, result):
        if not self._is_current():
            return
        self.thread = None
        self.result_path = self.input_path
        self._show_result(result)
        self.unsaved = self.project_dir is None  # in a project, it is saved just below
        r = result.report()
        log.info("done: %s, %d of %d cameras registered, %s, %s", r["method"], r["n_registered"], r["n_images"],
                 reprojection_summary(r), format_seconds(time.perf_counter() - self._run_t0))
        log.info("focal length: %s", focal_summary(r))
        if result.notes:  # core has logged them as warnings already
            self.statusBar().showMessage("Note: " + "; ".join(result.notes), 15000)
        if self.project_dir is not None:
            self.save_project(quiet=True)
        self._end_run("done")

    def _on_failed(self, kind, message):
        if not self._is_current():
            return
        self.thread = None
        self._end_run("failed")
        title = {"input": "Cannot read the input", "reconstruction": "Cannot reconstruct"}.get(kind, "Internal error")
        if kind == "internal":
            message += "\n\nThe log panel has the details." + (" The last result is unchanged." if self.result else "")
        self.error(title, message, already_logged=True)  # the worker logged it

    def _on_cancelled(self):
        if self._is_current():  # cancelled from inside (rare: the flag was set elsewhere)
            self.thread = None
            self._end_run("cancelled")

    def _on_thread_finished(self):
        t = self.sender()
        if t in self.zombies:
            self.zombies.remove(t)
            log.debug("the cancelled run has stopped")
        if t is self.thread:  # finished without a verdict (should not happen)
            self.thread = None
            self._end_run("failed")
        if t is not None:
            t.deleteLater()
        if not self.zombies and self._queued is not None:
            self._start(self._queued)

    def _end_run(self, outcome: str):
        self.progress_panel.end_run(outcome)
        self._set_running(False)
        self.run_outcome = outcome
        total = time.perf_counter() - getattr(self, "_run_t0", time.perf_counter())
        kept = " — the last result is unchanged" if self.result is not None else ""
        self.stage_label.setText({"done": f"Done in {format_seconds(total)}", "cancelled": f"Cancelled{kept}",
                                  "failed": f"Failed{kept}"}[outcome])
        self.run_finished.emit(outcome)

    def _set_running(self, running: bool):
        """Enable what makes sense: while running only Cancel (and the views); exports need a result."""
        for a in (self.act_open_folder, self.act_open_file, self.act_open_project, self.act_sample):
            a.setEnabled(not running)
        self.act_run.setEnabled(not running)
        self.act_cancel.setEnabled(running)
        self.settings.set_enabled_for_run(not running)
        has = self.result is not None
        for a in (self.act_export_colmap, self.act_export_ply, self.act_export_all):
            a.setEnabled(has)
        for a in (self.act_save, self.act_save_as):  # the cache may be written by the run: save after it
            a.setEnabled(not running and (self.input_path is not None or has))
        if running:
            self._status_timer.start()
            self.stage_label.setText("Starting…")
        else:
            self._status_timer.stop()

    def _update_stage_status(self):
        s = self.progress_panel.running_stage()
        if s is None or not self.is_running():
            return
        r = self.progress_panel.rows[s]
        pct = f" {100 * r.fraction:.0f}%" if r.bar.maximum() > 0 else ""
        self.stage_label.setText(f"● {LABELS[s]}{pct} · {self.progress_panel.eta_text(s)}"
                                 + (f" · {r.message}" if r.message else ""))

    # ------------------------------------------------------------------ results and views
    def _show_result(self, result):
        self.selection.clear()
        for d in (self.match_viewer, self.inspector):
            if d is not None:
                d.close()
        self.result = result
        for v in self.views.values():
            v.set_result(result)
        if result is None:
            self.result_path = None
        self._set_running(self.is_running())
        self._update_title()

    def maximise_view(self, name: str | None):
        for key, v in self.views.items():
            v.setVisible(name is None or key == name)
            b = v.panel.max_button
            b.blockSignals(True)
            b.setChecked(key == name)
            b.setIcon(qicon("restore" if key == name else "maximise"))
            b.blockSignals(False)
            self.act_max[key].setChecked(key == name)

    def open_match_viewer(self, p: int):
        if self.result is None:
            return
        from .dialogs.match_viewer import MatchViewer

        if self.match_viewer is None:
            self.match_viewer = MatchViewer(self)
        self.match_viewer.show_pair(self.result, p)
        self.match_viewer.show()
        self.match_viewer.raise_()

    def open_inspector(self, k: int):
        if self.result is None:
            return
        from .dialogs.triplet_inspector import TripletInspector

        if self.inspector is None:
            self.inspector = TripletInspector(self)
            self.inspector.camera_selected.connect(lambda i: self.selection.select_camera(i, "inspector"))
            self.inspector.triplet_selected.connect(lambda k: self.selection.select_triplet(k, "inspector"))
        self.inspector.show_triplet(self.result, k)
        self.inspector.show()
        self.inspector.raise_()

    def _selection_status(self):
        if self.result is None or self.is_running():
            return
        g = self.result.inputs.graph
        s = self.selection
        if s.camera is not None:
            self.stage_label.setText(f"Selected camera {s.camera}: {g.names[s.camera]}")
        elif s.triplet is not None:
            t = self.result.cover.triplets[s.triplet]
            self.stage_label.setText(f"Selected triplet {s.triplet}: " + ", ".join(g.names[i] for i in t))

    def _settings_changed(self):
        if self.result is not None and self.input_path is not None and not self.is_running():
            try:
                start = first_stage_to_run(self.result, self.result_path, self.input_path, self.settings.options())
            except (InputError, ValueError):
                return
            self.act_run.setToolTip("Nothing changed since the last run" if start is None else
                                    f"Run the pipeline from {LABELS[_progress_name(start)].lower()} "
                                    "(earlier stages are unchanged)")

    # ------------------------------------------------------------------ projects
    def save_project(self, quiet: bool = False) -> bool:
        if self.project_dir is None:
            return self.save_project_as()
        return self._save_to(self.project_dir, quiet)

    def save_project_as(self, folder: str | Path | None = None) -> bool:
        if folder is None:
            folder = self._ask_output_folder("Save project in folder (new or empty)")
            if not folder:
                return False
        folder = Path(folder)
        if folder.exists() and any(folder.iterdir()) and not projects.is_project(folder):
            self.error("Cannot save the project here", f"{folder} is not empty and is not a Linea project. "
                                                       "Choose a new or empty folder.")
            return False
        return self._save_to(folder, False)

    def _save_to(self, folder: Path, quiet: bool) -> bool:
        try:
            options = self.settings.options()
        except (InputError, ValueError):
            options = self.result.options if self.result is not None else PipelineOptions()
        try:
            projects.save_project(folder, self.input_path, options, self.result, cache_from=self.work_dir)
        except (OSError, projects.ProjectError) as e:
            self.error("Cannot save the project", str(e))
            return False
        self.project_dir = self.work_dir = folder.resolve()
        self.unsaved = False
        self._update_title()
        if not quiet:
            log.info("project saved in %s", folder)
        self.statusBar().showMessage(f"Project saved in {folder}", 4000)
        return True

    def load_project(self, folder: str | Path) -> bool:
        try:
            p = projects.load_project(folder)
        except projects.ProjectError as e:
            self.error("Cannot open the project", str(e))
            return False
        self.settings.set_options(p.options)
        self._fresh_status()
        self.input_path = p.input_path
        self.project_dir = self.work_dir = p.folder.resolve()
        self.unsaved = False
        self._show_result(p.result)
        self.result_path = self.input_path if p.result is not None else None
        if p.result is not None:
            self.progress_panel.show_result_timings(p.result.timings)
        else:
            self.progress_panel.reset()
        self._update_title()
        log.info("opened project %s (saved %s)%s", p.folder, p.saved_at, "" if p.result is None else
                 ": showing its last result")
        if p.warnings:
            self.show_message("Project opened with warnings", "\n".join(p.warnings), QMessageBox.Warning)
        return True

    # ------------------------------------------------------------------ export
    def _ask_output_folder(self, title: str) -> Path | None:
        """A folder to write into, new or existing, starting beside the input."""
        start = self.project_dir or (self.input_path.parent if self.input_path else None)
        return choose_output_folder(self, title, start)

    def _need_result(self) -> bool:
        if self.result is None:
            self.error("Nothing to export", "Run the pipeline first.")
            return False
        return True

    def export_colmap(self, folder=None):
        if not self._need_result():
            return False
        folder = folder or self._ask_output_folder("Export COLMAP model into (new or empty) folder")
        if not folder:
            return False
        from .export import export_colmap

        return self._export(lambda: export_colmap(self.result, folder), f"COLMAP model written to {folder}")

    def export_ply(self, path=None):
        if not self._need_result():
            return False
        path = path or QFileDialog.getSaveFileName(self, "Export point cloud", "points.ply", "PLY (*.ply)")[0]
        if not path:
            return False
        from .export import export_ply

        return self._export(lambda: export_ply(self.result, path), f"point cloud written to {path}")

    def export_all(self, folder=None):
        if not self._need_result():
            return False
        folder = folder or self._ask_output_folder("Export full output into (new or empty) folder")
        if not folder:
            return False
        from .export import export_all

        cache = self.work_dir / CACHE_FILES[0] if self.work_dir else None
        return self._export(lambda: export_all(self.result, folder, cache if cache and cache.exists() else None),
                            f"output folder written: {folder}")

    def _export(self, fn, done: str) -> bool:
        try:
            fn()
        except (InputError, OSError, ValueError) as e:
            self.error("Export failed", str(e))
            return False
        log.info("%s", done)
        self.statusBar().showMessage(done, 5000)
        return True

    def export_pngs(self, folder=None, size: tuple[int, int] | None = None) -> list[Path]:
        """window.png (a screenshot of the window) and graph.png, cover.png, scene.png: each view's own
        content rendered at `size` (asked for when not given), without the controls around it."""
        folder = folder or self._ask_output_folder("Save PNGs of the views into folder")
        if not folder:
            return []
        if size is None:
            text, ok = QInputDialog.getText(self, "PNG size", "Width × height of each view's PNG, in pixels:",
                                            text="1600x1000")
            if not ok:
                return []
            size = _parse_size(text)
            if size is None:
                self.error("Export failed", f"{text!r} is not a size: give width x height, e.g. 1600x1000")
                return []
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        out = []
        try:
            for name, fn in (("window", self.grab_window), ("graph", lambda: self.render_view("graph", size)),
                             ("cover", lambda: self.render_view("cover", size)), ("scene", None)):
                p = folder / f"{name}.png"
                if fn is None:  # the 3D view off screen, from where the user looks at it
                    if self.result is None:
                        continue
                    render_png(self.result, p, self.scene_view.model_box.currentData() or 0, size,
                               self.scene_view.options(), self.selection.camera, self.scene_view.plotter.camera_position)
                elif not fn().save(str(p)):
                    raise OSError(f"cannot write {p}")
                out.append(p)
        except OSError as e:
            self.error("Export failed", str(e))
            return out
        log.info("PNGs written to %s", folder)
        return out

    def render_view(self, name: str, size: tuple[int, int]) -> QImage:
        """The graph or cover view's drawing (all of it, not the part on screen) in an image of `size`."""
        canvas = self.views[name].canvas
        image = QImage(int(size[0]), int(size[1]), QImage.Format_ARGB32)
        image.fill(QColor(style.BACKGROUND))
        painter = QPainter(image)
        painter.setRenderHint(QPainter.Antialiasing)
        source = canvas.scene().itemsBoundingRect()
        pad = 0.04 * max(source.width(), source.height(), 1.0)
        canvas.scene().render(painter, QRectF(image.rect()), source.adjusted(-pad, -pad, pad, pad), Qt.KeepAspectRatio)
        painter.end()
        return image

    def grab_view(self, name: str) -> QImage:
        """A view panel (header, legend and canvas) as an image; the 3D canvas via its GL framebuffer."""
        v = self.views[name]
        if name == "scene":
            self.scene_view.plotter.render()
        QApplication.processEvents()
        return v.grab().toImage()

    def grab_window(self) -> QImage:
        self.scene_view.plotter.render()
        QApplication.processEvents()
        return self.grab().toImage()

    # ------------------------------------------------------------------ misc
    def _update_title(self):
        what = self.project_dir.name if self.project_dir else (self.input_path.name if self.input_path else "")
        self.setWindowTitle(f"Linea — {what}" if what else "Linea")
        parts = []
        if self.input_path is not None:
            parts.append(str(self.input_path))
        if self.project_dir is not None:
            parts.append(f"project {self.project_dir}")
        self.input_label.setText("  ·  ".join(parts))

    def about(self):
        self.show_message("About Linea", f"Linea {__version__}\n\nGlobal structure from motion that keeps working when "
                          "camera centres are collinear: tensor averaging with virtual cameras (VC) and rank-4 "
                          "averaging (R4).", QMessageBox.Information)

    def guide(self):
        self.show_message("Quick guide", GUIDE, QMessageBox.Information)

    def shortcuts(self):
        """The shortcuts as the actions define them, so the list cannot go stale."""
        rows = sorted({(a.text().replace("&", "").rstrip("…"), a.shortcut().toString(QKeySequence.NativeText))
                       for a in self.findChildren(QAction) if not a.shortcut().isEmpty()}, key=lambda r: r[1])
        self.show_message("Keyboard shortcuts", "\n".join(f"{key}\t{text}" for text, key in rows), QMessageBox.Information)

    def dragEnterEvent(self, e):
        if e.mimeData().hasUrls() and any(u.isLocalFile() for u in e.mimeData().urls()):
            e.acceptProposedAction()

    def dropEvent(self, e):
        paths = [u.toLocalFile() for u in e.mimeData().urls() if u.isLocalFile()]
        if paths:
            e.acceptProposedAction()
            QTimer.singleShot(0, lambda: self.open_path(paths[0]))

    def showEvent(self, e):
        """On first show, widen the settings where the window has room, so long method names read in full."""
        super().showEvent(e)
        if not getattr(self, "_docks_sized", False):
            self._docks_sized = True
            QTimer.singleShot(0, self._widen_settings)  # once polished: the style sheet sets the minimum widths

    def _widen_settings(self):
        spare = self.width() - self.minimumSizeHint().width()
        if spare > 0:
            self.resizeDocks([self.settings_dock], [self.settings_dock.width() + min(spare, 40)], Qt.Horizontal)

    def _answer_close(self, answer):
        if answer == QMessageBox.Save and not self.save_project_as():
            return  # the save was cancelled or failed: stay open
        if answer in (QMessageBox.Save, QMessageBox.Discard):
            self.unsaved = False
            QTimer.singleShot(0, self.close)

    def closeEvent(self, e):
        if self.ask_before_closing and self.unsaved and self.result is not None:
            e.ignore()  # answered in _answer_close, without blocking the event loop
            if not any(b.windowTitle() == "Unsaved result" for b in self.message_boxes):
                box = QMessageBox(QMessageBox.Question, "Unsaved result",
                                  "The last reconstruction is in no project yet. Save it before quitting?",
                                  QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel, self)
                box.buttonClicked.connect(lambda button, b=box: self._answer_close(b.standardButton(button)))
                self._open_box(box)
            return
        for d in (self.match_viewer, self.inspector):  # the inspector may be computing on a thread of its own
            if d is not None:
                d.close()
        for t in [self.thread, *self.zombies]:
            if t is not None:
                t.cancel()
        for t in [self.thread, *self.zombies]:
            if t is not None:
                t.wait(3000)
        self.thread = None
        LogPanel.uninstall(self.log_handler)
        try:
            self.scene_view.plotter.close()
        except Exception:
            pass
        super().closeEvent(e)


def _parse_size(text: str) -> tuple[int, int] | None:
    """(width, height) from "1600x1000" (or 1600×1000); None unless both are whole numbers of 16 or more."""
    parts = text.lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        return None
    w, h = (int(p) for p in parts)
    return (w, h) if min(w, h) >= 16 else None


def focal_summary(report: dict) -> str:
    """The final focal length of each model and where it came from, from a run's report."""
    parts = []
    for m in report["models"]:
        if "focal_px_median" not in m:
            continue
        if "focal_prior_px" in m:
            how = "refined in BA from" if m["focal_refined_in_ba"] else "held at"
            parts.append(f"{m['focal_px_median']:.0f} px ({how} {report['calibration_source']}, "
                         f"{m['focal_prior_px']:.0f} px)")
        else:
            parts.append(f"{m['focal_px_median']:.0f} px (self-calibrated)")
    return "; ".join(parts) or "none (projective result)"


def _progress_name(run_stage: str) -> str:
    """The first progress stage (a row of the progress panel) of one of core's table stages."""
    return next(s.reports[0] for s in STAGE_TABLE if s.name == run_stage)
