"""The settings panel: every option of `linea reconstruct`, with core's defaults and a tooltip each.

The panel owns no defaults of its own: it reads them from core's option
dataclasses (`PipelineOptions`, `FrontendOptions`, `CoverOptions`), so the
GUI and the CLI can never disagree. `options()` builds a `PipelineOptions`;
`set_options()` shows one (from a project file or the command line).
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout,
                               QLabel, QLineEdit, QPushButton, QScrollArea, QSpinBox, QToolButton, QVBoxLayout, QWidget)

from core.errors import InputError
from core.frontend.run import FrontendOptions
from core.graph.cover import CoverOptions
from core.methods import AUTO
from core.methods import METHODS as CORE_METHODS
from core.pipeline import CALIBRATION_FILES, Intrinsics, PipelineOptions
from core.solver import VIRTUAL_CAMERAS

from .views.panel import compact

METHODS = [(AUTO, "Auto", "Picks R4 when the whole set of cameras is on one line, VC otherwise, and says why in the "
            "log.")] + [(m.name, m.label, m.summary) for m in CORE_METHODS.values()]
CALIBRATIONS = [
    ("file", "From file", "Intrinsics from a file: KITTI calib.txt, a 3×3 K.txt, or COLMAP cameras.txt/.bin."),
    ("focal", "Focal length", "One focal length in pixels for every image; the principal point is the image centre."),
    ("auto", "EXIF (automatic)", "Focal length from each image's EXIF tags where present; without it the run is "
     "uncalibrated. Linea says in the log which source it used."),
    ("none", "Uncalibrated", "Ignore any intrinsics: projective reconstruction, then self-calibration to a "
     "metric model (the path no peer offers)."),
]


def _cos_to_deg(c: float) -> float:
    return math.degrees(math.acos(min(max(c, 0.0), 1.0)))


class SettingsPanel(QWidget):
    """Grouped form of the pipeline options. Emits `changed` on any edit."""

    changed = Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        d = PipelineOptions()
        fe, cov = FrontendOptions(), CoverOptions()
        self._base = d
        self._suggested: Path | None = None  # a calibration file taken from the open folder

        # method
        self.method = QComboBox()
        for key, label, tip in METHODS:
            self.method.addItem(label, key)
            self.method.setItemData(self.method.count() - 1, tip, Qt.ToolTipRole)
        self.method.setToolTip("Averaging method. " + " ".join(f"{label}: {tip}" for _, label, tip in METHODS[:3]))

        self.virtual = QComboBox()
        for key in VIRTUAL_CAMERAS:
            self.virtual.addItem(key.capitalize(), key)
        self.virtual.setToolTip("VC's virtual cameras (paper section 4.2). Auto: built, except for calibrated runs, "
                                "whose centres are re-solved from all tracks and came out the same without them. "
                                "On: always, to see what they change in the triplet inspector.")

        # calibration
        self.calibration = QComboBox()
        for key, label, tip in CALIBRATIONS:
            self.calibration.addItem(label, key)
            self.calibration.setItemData(self.calibration.count() - 1, tip, Qt.ToolTipRole)
        self.calibration.setToolTip("Where the camera intrinsics come from. File and focal length make the run "
                                    "calibrated (essential matrices); uncalibrated runs self-calibrate at the end.")
        self.calib_file = QLineEdit()
        self.calib_file.setPlaceholderText("calib.txt, K.txt or cameras.txt")
        self.calib_file.setToolTip("The calibration file: KITTI calib.txt (P0 line), a 3×3 K.txt, or a COLMAP "
                                   "cameras file. Opening a folder that holds calib.txt or K.txt fills this in.")
        self.calib_browse = QToolButton(text="…")
        self.calib_browse.setToolTip("Choose the calibration file")
        self.calib_browse.clicked.connect(self._browse_calibration)
        self.focal = QDoubleSpinBox(decimals=1, minimum=1.0, maximum=1e6, value=1000.0, suffix=" px")
        self.focal.setToolTip("Focal length in pixels, the same for every image; the principal point is the image centre.")

        # matching
        self.extractor = QComboBox()
        self.extractor.addItem("OpenCV SIFT", "opencv")
        self.extractor.addItem("COLMAP's SIFT", "pycolmap")
        self.extractor.setToolTip("Feature extractor. OpenCV's is the fast default; COLMAP's (the one GLOMAP and "
                                  "COLMAP use) finds more matches on small or low-contrast photos, at 2 to 5 times "
                                  "the front end's time (README, \"Photo collections\").")
        self.pairing = QComboBox()
        self.pairing.addItem("Sequential", "sequential")
        self.pairing.addItem("Exhaustive", "exhaustive")
        self.pairing.setToolTip("Which image pairs are matched. Sequential: each image with the next N "
                                "(for videos and drives). Exhaustive: every pair (unordered photo sets, slower).")
        self.overlap = QSpinBox(minimum=1, maximum=1000, value=fe.overlap)
        self.overlap.setToolTip("Sequential pairing: match each image with the next N images in name order.")
        self.threads = QSpinBox(minimum=1, maximum=256, value=os.cpu_count() or 1)
        self.threads.setToolTip("Worker processes for feature extraction, matching and the self-calibration "
                                "windows of a long uncalibrated input, and threads for the averaging's "
                                "projections and the triangulations. Changes speed only, never the result.")
        self.min_inliers = QSpinBox(minimum=8, maximum=10000, value=fe.min_inliers)
        self.min_inliers.setToolTip("Fewest verified matches that make a pair an edge of the viewing graph.")

        # collinearity
        self.angle = QDoubleSpinBox(decimals=4, minimum=0.5, maximum=0.99999, singleStep=0.001,
                                    value=cov.angle_cos_threshold)
        self.angle.setToolTip("A triplet is collinear when the largest |cos| of the angles between its translation "
                              "directions is at least this (0.985 ≈ 10°). Used with calibration, and as a second "
                              "test without it.")
        self.angle_deg = QLabel()
        self.angle_deg.setObjectName("muted")
        self.epipole = QDoubleSpinBox(decimals=4, minimum=0.0, maximum=1.0, singleStep=0.005,
                                      value=cov.epipole_threshold)
        self.epipole.setToolTip("Uncalibrated: a triplet is collinear when, in some image, its two epipoles are "
                                "closer than this fraction of their distance to the principal point (reference: 0.03).")
        self.max_error = QDoubleSpinBox(decimals=3, minimum=0.0, maximum=10.0, singleStep=0.05, value=cov.max_error)
        self.max_error.setToolTip("Pruning of outlier triplets: a triplet whose error score (the relative change a "
                                  "short single-triplet averaging makes to its tensors) is above this, and above "
                                  f"{getattr(cov, 'bad_error_factor', 3.0):g}× the cover's median score, is dropped if the cover "
                                  "stays connected.")

        # refinement
        self.ba = QCheckBox("Bundle adjustment")
        self.ba.setChecked(d.bundle_adjustment)
        self.ba.setToolTip("Refine cameras and points by bundle adjustment (pycolmap / Ceres) after averaging. "
                           "Uncalibrated runs also get projective BA. Runs in a separate process that Cancel stops.")
        self.resection = QCheckBox("Register left-over images")
        self.resection.setChecked(d.resection)
        self.resection.setToolTip("After the first BA round, register the images that no triplet placed from the "
                                  "model's points (P3P RANSAC, at least 30 inliers) or, seeing fewer, on a verified "
                                  "pair with a registered image (at least 5 points), and leave out a model whose "
                                  "cameras all joined a larger one.")
        self.seed = QSpinBox(minimum=0, maximum=2 ** 31 - 1, value=d.seed)
        self.seed.setToolTip("Random seed for RANSAC and sampling: a run is deterministic for a given seed.")

        reset = QPushButton("Reset to defaults")
        reset.setToolTip("Restore core's default for every setting (the defaults of linea reconstruct)")
        reset.clicked.connect(lambda: self.set_options(PipelineOptions()))

        def form(title, rows):
            box = QGroupBox(title)
            f = QFormLayout(box)
            f.setLabelAlignment(Qt.AlignLeft)
            f.setFieldGrowthPolicy(QFormLayout.AllNonFixedFieldsGrow)
            f.setContentsMargins(8, 6, 8, 6)
            f.setVerticalSpacing(6)
            for label, w in rows:
                if label is None:
                    f.addRow(w)
                else:
                    lab = QLabel(label)
                    lab.setToolTip(w.toolTip() if isinstance(w, QWidget) else "")
                    f.addRow(lab, w)
            return box

        file_row = QWidget()
        fl = QHBoxLayout(file_row)
        fl.setContentsMargins(0, 0, 0, 0)
        fl.addWidget(self.calib_file, 1)
        fl.addWidget(self.calib_browse)
        file_row.setToolTip(self.calib_file.toolTip())
        self._file_row = file_row
        angle_row = QWidget()
        al = QHBoxLayout(angle_row)
        al.setContentsMargins(0, 0, 0, 0)
        al.addWidget(self.angle, 1)
        al.addWidget(self.angle_deg)
        angle_row.setToolTip(self.angle.toolTip())

        inner = QWidget()
        lay = QVBoxLayout(inner)
        lay.setContentsMargins(6, 0, 6, 6)
        lay.addWidget(form("Method", [("Method", self.method), ("Virtual cameras", self.virtual)]))
        self._calib_box = form("Calibration", [("Source", self.calibration), ("File", file_row), ("Focal", self.focal)])
        lay.addWidget(self._calib_box)
        lay.addWidget(form("Matching", [("Features", self.extractor), ("Pairing", self.pairing),
                                        ("Overlap", self.overlap), ("Min. inliers", self.min_inliers),
                                        ("Threads", self.threads)]))
        lay.addWidget(form("Collinearity", [("Angle |cos| ≥", angle_row), ("Epipole ratio <", self.epipole),
                                            ("Triplet error ≤", self.max_error)]))
        lay.addWidget(form("Refinement", [(None, self.ba), (None, self.resection), ("Seed", self.seed)]))
        lay.addWidget(reset)
        lay.addStretch(1)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(inner)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        outer = QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.addWidget(scroll)
        self._scroll = scroll

        for w in (self.method, self.virtual, self.calibration, self.extractor, self.pairing):
            w.currentIndexChanged.connect(self._edited)
            compact(w, 8)  # they fill the column; the panel need not be as wide as the longest item
        for w in (self.overlap, self.threads, self.min_inliers, self.seed):
            w.valueChanged.connect(self._edited)
        for w in (self.focal, self.angle, self.epipole, self.max_error):
            w.valueChanged.connect(self._edited)
        self.calib_file.textChanged.connect(self._edited)
        self.ba.toggled.connect(self._edited)
        self.resection.toggled.connect(self._edited)
        self.set_options(d)

    # ------------------------------------------------------------------

    def showEvent(self, e):
        """Wide enough for the controls and the scroll bar beside them, which would otherwise cover their right
        edge; measured once shown, when the style sheet has set the controls' padding."""
        super().showEvent(e)
        scroll = self._scroll
        scroll.setMinimumWidth(scroll.widget().minimumSizeHint().width() + scroll.verticalScrollBar().sizeHint().width()
                               + 2 * scroll.frameWidth())
    def widgets(self) -> list[QWidget]:
        """Every input widget (the tests check each has a tooltip)."""
        return [self.method, self.virtual, self.calibration, self.calib_file, self.calib_browse, self.focal,
                self.extractor, self.pairing,
                self.overlap, self.threads, self.min_inliers, self.angle, self.epipole, self.max_error, self.ba,
                self.resection, self.seed]

    def calibration_source(self) -> str:
        return self.calibration.currentData()

    def options(self) -> PipelineOptions:
        """The options shown, as core's PipelineOptions. Raises InputError on an incomplete form."""
        src = self.calibration_source()
        file = self.calib_file.text().strip()
        if src == "file" and not file:
            raise InputError("choose a calibration file, or pick another calibration source")
        intrinsics = Intrinsics(src, file=file if src == "file" else None,
                                focal=float(self.focal.value()) if src == "focal" else None)
        b = self._base
        features = replace(b.frontend.features, backend=self.extractor.currentData())
        frontend = replace(b.frontend, features=features, pairing=self.pairing.currentData(),
                           overlap=int(self.overlap.value()),
                           threads=int(self.threads.value()), min_inliers=int(self.min_inliers.value()))
        cover = replace(b.solver.cover, angle_cos_threshold=float(self.angle.value()),
                        epipole_threshold=float(self.epipole.value()), max_error=float(self.max_error.value()))
        seed = int(self.seed.value())
        solver = replace(b.solver, cover=cover, virtual_cameras=self.virtual.currentData())
        return replace(b, method=self.method.currentData(), intrinsics=intrinsics, frontend=frontend, solver=solver,
                       bundle_adjustment=self.ba.isChecked(), resection=self.resection.isChecked(), seed=seed)

    def set_options(self, o: PipelineOptions) -> None:
        """Show `o`; options the form has no widget for are kept and passed through."""
        self._base = o
        blockers = [w.blockSignals(True) for w in self.widgets()]
        try:
            self.method.setCurrentIndex(max(self.method.findData(o.method), 0))
            self.virtual.setCurrentIndex(max(self.virtual.findData(o.solver.virtual_cameras), 0))
            if o.intrinsics.source == "file":
                self.calib_file.setText(str(o.intrinsics.file))
            elif o.intrinsics.source == "focal":
                self.focal.setValue(float(o.intrinsics.focal))
            src = o.intrinsics.source
            self.calibration.setCurrentIndex(self.calibration.findData(src))
            fe = o.frontend
            self.extractor.setCurrentIndex(max(self.extractor.findData(fe.features.backend), 0))
            self.pairing.setCurrentIndex(max(self.pairing.findData(fe.pairing), 0))
            self.overlap.setValue(fe.overlap)
            self.threads.setValue(max(fe.threads, 1) if fe.threads > 1 else (os.cpu_count() or 1))
            self.min_inliers.setValue(fe.min_inliers)
            c = o.solver.cover
            self.angle.setValue(c.angle_cos_threshold)
            self.epipole.setValue(c.epipole_threshold)
            self.max_error.setValue(c.max_error)
            self.ba.setChecked(o.bundle_adjustment)
            self.resection.setChecked(o.resection)
            self.seed.setValue(o.seed)
        finally:
            for w, b in zip(self.widgets(), blockers):
                w.blockSignals(b)
        self._sync()
        self.changed.emit()

    def suggest_calibration(self, folder: str | Path) -> Path | None:
        """If the image folder holds a calibration file and none is chosen, use it; returns the file."""
        folder = Path(folder)
        if not folder.is_dir() or self.calibration_source() != "auto":
            return None
        for name in CALIBRATION_FILES:
            f = folder / name
            if f.is_file():
                self.calib_file.setText(str(f))
                self.calibration.setCurrentIndex(self.calibration.findData("file"))
                self._suggested = f
                return f
        return None

    def forget_suggested_calibration(self) -> Path | None:
        """Drop a calibration file that `suggest_calibration` took from the previous folder; returns it.

        It describes that folder's camera, not the next one's: carried over,
        it gives a wrong model without a word. A file the user chose (or
        edited) stays, and the caller says so.
        """
        f, self._suggested = self._suggested, None
        if f is None or self.calibration_source() != "file" or self.calib_file.text().strip() != str(f):
            return None
        self.calib_file.setText("")
        self.calibration.setCurrentIndex(self.calibration.findData("auto"))
        return f

    def set_enabled_for_run(self, enabled: bool) -> None:
        for w in self.widgets():
            w.setEnabled(enabled)
        if enabled:
            self._sync()

    # ------------------------------------------------------------------
    def _edited(self, *_):
        self._sync()
        self.changed.emit()

    def _sync(self):
        src = self.calibration_source()
        self._file_row.setVisible(src == "file")
        self.focal.setVisible(src == "focal")
        f = self._calib_box.layout()
        for w in (self._file_row, self.focal):
            lab = f.labelForField(w)
            if lab is not None:
                lab.setVisible(w.isVisibleTo(self._calib_box))
        self.overlap.setEnabled(self.pairing.currentData() == "sequential" and self.pairing.isEnabled())
        self.angle_deg.setText(f"≈ {_cos_to_deg(self.angle.value()):.1f}°")

    def _browse_calibration(self):
        start = self.calib_file.text() or str(Path.home())
        path, _ = QFileDialog.getOpenFileName(self, "Calibration file", start,
                                              "Calibration (*.txt *.bin);;All files (*)")
        if path:
            self.calib_file.setText(path)
