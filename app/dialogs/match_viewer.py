"""The match viewer: the two images of a verified pair with their inlier and outlier matches.

Inliers (passed the two-view RANSAC test) are green, outliers (putative
matches the test rejected) red; each set has a toggle, and a slider thins
the lines so a pair with thousands of matches stays readable.
"""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtGui import QBrush, QColor, QPen
from PySide6.QtWidgets import QCheckBox, QDialog, QHBoxLayout, QLabel, QPushButton, QSlider, QVBoxLayout

from core import explain

from .. import style
from ..icons import qicon
from ..screen import fit_to_screen
from .image_canvas import ImageCanvas, image_path, load_image


class MatchViewer(QDialog):
    def __init__(self, parent=None):
        super().__init__(parent)
        self.setWindowTitle("Matches")
        fit_to_screen(self, 1100, 780)
        self.canvas = ImageCanvas()
        self.show_inliers = QCheckBox("Inliers", checked=True)
        self.show_inliers.setToolTip("Matches that passed the two-view geometry test (RANSAC on F or E)")
        self.show_outliers = QCheckBox("Outliers", checked=True)
        self.show_outliers.setToolTip("Putative descriptor matches that the two-view test rejected")
        self.density = QSlider(Qt.Horizontal, minimum=10, maximum=100, value=40)
        self.density.setToolTip("Percentage of the matches to draw (evenly thinned) so dense pairs stay readable")
        fit = QPushButton(icon=qicon("fit"), text="Fit")
        fit.setToolTip("Fit both images in the window")
        fit.clicked.connect(self.canvas.fit)
        self.info = QLabel()
        self.info.setObjectName("muted")
        self.info.setTextFormat(Qt.RichText)
        for w in (self.show_inliers, self.show_outliers):
            w.toggled.connect(self._draw)
        self.density.valueChanged.connect(self._draw)
        bar = QHBoxLayout()
        bar.addWidget(self.show_inliers)
        bar.addWidget(self.show_outliers)
        bar.addSpacing(12)
        bar.addWidget(QLabel("Drawn"))
        bar.addWidget(self.density)
        bar.addStretch(1)
        bar.addWidget(fit)
        lay = QVBoxLayout(self)
        lay.addLayout(bar)
        lay.addWidget(self.canvas, 1)
        lay.addWidget(self.info)
        self.result = None
        self.pair = None
        self.n_drawn = {"inliers": 0, "outliers": 0}
        self._overlay = []

    def show_pair(self, result, p: int) -> None:
        self.result, self.pair = result, int(p)
        g = result.inputs.graph
        i, j = map(int, g.pairs[p])
        self.xi, self.xj, self.oi, self.oj = explain.pair_matches(g, p)
        info = explain.pair_record(result, p)
        self.setWindowTitle(f"Matches: {g.names[i]} — {g.names[j]}")
        imgs = [load_image(image_path(result, i)), load_image(image_path(result, j))]
        self.canvas.set_images(imgs, g.sizes[[i, j]], [g.names[i], g.names[j]])
        self.show_outliers.setEnabled(g.putative is not None)
        self.show_inliers.setText(f"Inliers ({len(self.xi)})")
        self.show_outliers.setText(f"Outliers ({len(self.oi)})" if g.putative is not None else "Outliers (not stored)")
        res = "not averaged" if np.isnan(info.residual) else f"{info.residual:.4f}"
        self.info.setText(f"{info.n_inliers} inliers" + (f" of {info.n_putative} putative matches" if info.n_putative is not None else "")
                          + f" · tensor residual after averaging: {res}"
                          + " · <span style='color:%s'>━ inlier</span> <span style='color:%s'>━ outlier</span>"
                          % (style.ROLE["inlier"], style.ROLE["outlier"]))
        self._overlay = []
        self._draw()

    def _draw(self, *_):
        if self.result is None:
            return
        sc = self.canvas.scene()
        for it in self._overlay:
            sc.removeItem(it)
        self._overlay = []
        frac = self.density.value() / 100.0
        self.n_drawn = {"inliers": 0, "outliers": 0}
        for key, a, b, color, on in (("outliers", self.oi, self.oj, style.ROLE["outlier"], self.show_outliers.isChecked()),
                                     ("inliers", self.xi, self.xj, style.ROLE["inlier"], self.show_inliers.isChecked())):
            if not on or len(a) == 0:
                continue
            m = max(1, int(round(len(a) * frac)))
            idx = np.unique(np.linspace(0, len(a) - 1, m).round().astype(int))
            c = QColor(color)
            c.setAlpha(190 if key == "inliers" else 150)
            pen = QPen(c, 1.2)
            pen.setCosmetic(True)
            dot = QBrush(c)
            for k in idx:
                p = self.canvas.to_scene(0, a[k])
                q = self.canvas.to_scene(1, b[k])
                self._overlay.append(sc.addLine(p.x(), p.y(), q.x(), q.y(), pen))
                for s in (p, q):
                    self._overlay.append(sc.addEllipse(s.x() - 2, s.y() - 2, 4, 4, QPen(Qt.NoPen), dot))
            self.n_drawn[key] = len(idx)
