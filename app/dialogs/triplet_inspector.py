"""The triplet inspector: why a triplet is collinear, and what Linea did about it.

Its three images, with the epipoles of the other two cameras drawn in each
(for collinear centres, the two epipoles of an image fall on one point),
the chosen 3-view correspondence and the epipolar lines through it (which
coincide when the centres are collinear: a point cannot be transferred,
which is exactly why such triplets need a virtual camera or rank-4
averaging). Beside them: the collinearity measures against their
thresholds, why the triplet was kept, dropped or given a virtual camera,
and its consistency residuals. For a triplet with a virtual camera it also
shows what that changed: its cameras before BA against those of the same
run without virtual cameras, computed on a thread when first asked for.
"""

from __future__ import annotations

import html
import math

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, QThread, Signal
from PySide6.QtGui import QBrush, QColor, QFont, QPainter, QPainterPath, QPen, QPolygonF
from PySide6.QtWidgets import (QCheckBox, QDialog, QGraphicsItem, QHBoxLayout, QLabel, QPushButton, QSplitter, QTextBrowser,
                               QVBoxLayout, QWidget)

from core import explain
from core.methods import METHODS

from .. import style
from ..icons import qicon
from ..screen import fit_to_screen
from ..views.graph_view import short_name
from .image_canvas import ImageCanvas, clip_line, image_path, load_image


class MeasureGauge(QWidget):
    """A horizontal scale with a threshold: the 'collinear' side is tinted, the value is a marker."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setMinimumHeight(46)
        self.value = self.threshold = 0.0
        self.vmax = 1.0
        self.label = ""
        self.unit = ""
        self.active = True

    def set_measure(self, label: str, value: float, threshold: float, unit: str = "", active: bool = True):
        self.label, self.value, self.threshold, self.unit, self.active = label, value, threshold, unit, active
        v = value if math.isfinite(value) else threshold
        self.vmax = max(2.5 * threshold, 1.15 * v, 1e-9)
        self.update()

    def paintEvent(self, e):
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing)
        w = self.width()
        x0, x1, y = 8.0, w - 8.0, 30.0
        scale = (x1 - x0) / self.vmax
        alpha = 255 if self.active else 110
        zone = QColor(style.ROLE["collinear"])
        zone.setAlpha(int(0.35 * alpha))
        p.setPen(Qt.NoPen)
        p.setBrush(QColor(style.SURFACE))
        p.drawRoundedRect(QRectF(x0, y - 4, x1 - x0, 8), 4, 4)
        p.setBrush(zone)
        p.drawRoundedRect(QRectF(x0, y - 4, self.threshold * scale, 8), 4, 4)
        tx = x0 + self.threshold * scale
        p.setPen(QPen(QColor(style.TEXT), 1.5))
        p.drawLine(QPointF(tx, y - 8), QPointF(tx, y + 8))
        f = QFont(self.font())
        f.setPointSizeF(8.5)
        p.setFont(f)
        p.setPen(QColor(style.MUTED))
        p.drawText(QRectF(x0, 0, x1 - x0, 16), Qt.AlignLeft, self.label + ("" if self.active else "  (not used: calibrated)"))
        fmt = (lambda v: f"{v:.2f}{self.unit}") if self.unit == "°" else (lambda v: f"{v:.4f}")
        thr = f"{self.threshold:.1f}°" if self.unit == "°" else fmt(self.threshold)  # as the text and Settings say it
        p.drawText(QRectF(tx - 60, y + 6, 120, 14), Qt.AlignHCenter, "threshold " + thr)
        if math.isfinite(self.value):
            vx = x0 + min(self.value, self.vmax) * scale
            c = QColor(style.ROLE["collinear"] if self.value < self.threshold else style.ROLE["normal"])
            c.setAlpha(alpha)
            p.setBrush(c)
            p.setPen(QPen(QColor("#0d0f12"), 1))
            p.drawPolygon(QPolygonF([QPointF(vx, y + 5), QPointF(vx - 6, y - 7), QPointF(vx + 6, y - 7)]))
            p.setPen(c)
            p.drawText(QRectF(x0, 0, x1 - x0, 16), Qt.AlignRight, fmt(self.value))
        p.end()


class WithoutVirtualCameras(QThread):
    """`explain.models_without_virtual_cameras(result)` off the GUI thread; `done(result, models or error)`."""

    done = Signal(object, object)

    def __init__(self, result, parent=None):
        super().__init__(parent)
        self.result = result

    def run(self):
        try:
            out = explain.models_without_virtual_cameras(self.result, cancel=self.isInterruptionRequested)
        except Exception as e:  # the run cannot be redone without them: said in the text
            out = e
        if not self.isInterruptionRequested():  # a stopped run is no answer
            self.done.emit(self.result, out)


class TripletInspector(QDialog):
    """Non-modal; `show_triplet(result, k)` fills it. `camera_selected` lets the window link selection."""

    camera_selected = Signal(int)
    triplet_selected = Signal(int)  # the user stepped to another triplet: the main window follows

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setWindowTitle("Triplet inspector")
        fit_to_screen(self, 1280, 860)
        self._without = None  # (result, models before BA without virtual cameras, or the error)
        self._worker = None
        self.canvas = ImageCanvas()
        self.show_epipoles = QCheckBox("Epipoles", checked=True)
        self.show_epipoles.setToolTip("In each image, the epipoles of the other two cameras (where their centres project)")
        self.show_lines = QCheckBox("Epipolar lines", checked=True)
        self.show_lines.setToolTip("Epipolar lines of the chosen match from the other two views; for collinear "
                                   "centres they coincide, so the point cannot be transferred")
        self.show_matches = QCheckBox("3-view matches", checked=True)
        self.show_matches.setToolTip("A sample of the tracks seen in all three images")
        for c in (self.show_epipoles, self.show_lines, self.show_matches):
            c.toggled.connect(self._draw_overlays)
        self.prev_button = QPushButton("◀ Previous")
        self.prev_button.setToolTip("The previous triplet kept in the cover")
        self.next_button = QPushButton("Next ▶")
        self.next_button.setToolTip("The next triplet kept in the cover")
        self.next_collinear = QPushButton("Next collinear")
        self.next_collinear.setToolTip("The next kept collinear triplet")
        fit = QPushButton(icon=qicon("fit"), text="Fit")
        fit.setToolTip("Fit the three images in the window")
        fit.clicked.connect(self.canvas.fit)
        self.prev_button.clicked.connect(lambda: self._step(-1))
        self.next_button.clicked.connect(lambda: self._step(+1))
        self.next_collinear.clicked.connect(self._step_collinear)
        self.title = QLabel()
        self.title.setObjectName("viewTitle")
        self.camera_labels = [QLabel() for _ in range(3)]
        chips = QHBoxLayout()
        chips.addWidget(self.title)
        chips.addSpacing(12)
        for lab in self.camera_labels:
            lab.setTextFormat(Qt.RichText)
            lab.setCursor(Qt.PointingHandCursor)
            chips.addWidget(lab)
        chips.addStretch(1)
        for b in (self.prev_button, self.next_button, self.next_collinear):
            chips.addWidget(b)

        self.angle_gauge = MeasureGauge()
        self.ratio_gauge = MeasureGauge()
        self.text = QTextBrowser()
        self.text.setOpenLinks(False)
        side = QWidget()
        sl = QVBoxLayout(side)
        sl.setContentsMargins(6, 0, 0, 0)
        cap = QLabel("COLLINEARITY")
        cap.setObjectName("muted")
        sl.addWidget(cap)
        sl.addWidget(self.angle_gauge)
        sl.addWidget(self.ratio_gauge)
        sl.addWidget(self.text, 1)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        bar = QHBoxLayout()
        for c in (self.show_epipoles, self.show_lines, self.show_matches):
            bar.addWidget(c)
        bar.addStretch(1)
        bar.addWidget(fit)
        ll.addLayout(bar)
        ll.addWidget(self.canvas, 1)
        split = QSplitter(Qt.Horizontal)
        split.addWidget(left)
        split.addWidget(side)
        split.setStretchFactor(0, 3)
        split.setStretchFactor(1, 1)
        split.setSizes([900, 380])
        lay = QVBoxLayout(self)
        lay.addLayout(chips)
        lay.addWidget(split, 1)
        self.result = None
        self.info: explain.TripletRecord | None = None
        self._overlay = []
        self.drawn = {}
        for k, lab in enumerate(self.camera_labels):
            lab.mousePressEvent = (lambda e, k=k: self._camera_clicked(k))

    # ------------------------------------------------------------------
    def show_triplet(self, result, k: int) -> None:
        self.result = result
        info = self.info = explain.triplet_record(result, int(k))
        g = result.inputs.graph
        a, b, c = info.cameras
        self.setWindowTitle(f"Triplet {k}: {', '.join(info.names)}")
        self.title.setText(f"Triplet {k}")
        role = "collinear" if info.collinear else "normal"
        for lab, i, name in zip(self.camera_labels, info.cameras, info.names):
            lab.setText(f'<span style="color:{style.ROLE[role]}">●</span> {html.escape(name)}')
            lab.setToolTip(f"Image {i}: {name}. Click to select this camera in the views")
        imgs = [load_image(image_path(result, i)) for i in info.cameras]
        titles = [f"{name}  (image {i})" for name, i in zip(info.names, info.cameras)]
        self.canvas.set_images(imgs, g.sizes[[a, b, c]], titles)
        self.angle_gauge.set_measure("smallest angle between translation directions", info.angle_deg,
                                     info.angle_threshold_deg, "°")
        self.ratio_gauge.set_measure("epipole ratio (reference measure)", info.epipole_ratio, info.epipole_threshold,
                                     active=not info.calibrated)
        if info.virtual is not None:
            self._compute_without(result)
        self.text.setHtml(self._html(info))
        self._overlay = []
        self._draw_overlays()
        self.prev_button.setEnabled(self._neighbour(-1) is not None)
        self.next_button.setEnabled(self._neighbour(+1) is not None)

    def _neighbour(self, d: int) -> int | None:
        """The kept triplet before (d < 0) or after the one shown, as the cover view lists them; None at an end."""
        kept = np.flatnonzero(self.result.cover.kept)
        side = kept[kept < self.info.index] if d < 0 else kept[kept > self.info.index]
        return None if len(side) == 0 else int(side[-1] if d < 0 else side[0])

    def _go(self, k: int) -> None:
        self.show_triplet(self.result, k)
        self.triplet_selected.emit(k)

    def _step(self, d):
        if self.result is not None and self.info is not None:
            k = self._neighbour(d)
            if k is not None:
                self._go(k)

    def _step_collinear(self):
        if self.result is None or self.info is None:
            return
        c = self.result.cover
        cand = np.flatnonzero(c.kept & c.collinear)
        if len(cand):
            later = cand[cand > self.info.index]
            self._go(int(later[0] if len(later) else cand[0]))

    def _camera_clicked(self, k):
        if self.info is not None:
            self.camera_selected.emit(int(self.info.cameras[k]))

    # ------------------------------------------------------------------
    def _html(self, t: explain.TripletRecord) -> str:
        r = self.result
        method = METHODS[r.cover.method]
        pill_c = style.ROLE["collinear"] if t.collinear else style.ROLE["normal"]
        status_c = "#3ddc84" if t.kept else style.MUTED
        out = [f'<p><span style="color:{status_c};font-weight:600">{t.status.upper()}</span> &nbsp;'
               f'<span style="color:{pill_c};font-weight:600">{"COLLINEAR" if t.collinear else "GENERAL POSITION"}</span></p>']
        thr = f"{t.angle_threshold_deg:.1f}°"
        if t.collinear:
            why = (f"The smallest angle between its translation directions is {t.angle_deg:.2f}°, below {thr} "
                   f"(max |cos| {t.angle_cos:.5f} ≥ {t.angle_cos_threshold})")
            if not t.calibrated and t.epipole_ratio < t.epipole_threshold:
                why += f", and its epipole ratio {t.epipole_ratio:.4f} is below {t.epipole_threshold}"
            why += ": its three centres are (nearly) on one line."
        else:
            why = (f"The smallest angle between its translation directions is {t.angle_deg:.2f}° (threshold {thr}): "
                   "its centres are in general position.")
        out.append(f"<p>{why}</p>")
        if t.kept and t.virtual is not None:
            act = (f"VC keeps it and adds <b style='color:{style.ROLE['virtual']}'>virtual camera v{t.virtual}</b> "
                   f"(node {t.virtual_node}) at the 3D point of the chosen match, off the line of centres, so the "
                   "triplets it forms with the real cameras are in general position.")
            if math.isnan(t.averaging_residual):
                act += (" The triplet itself is not averaged: its third pair of eigenvalues would be noise on the "
                        "rank-6 set, so its pairs are averaged through the virtual camera's triplets. It is "
                        "still recovered from all its 3-view matches and stitched.")
        elif t.kept and method.rank4:
            act = "R4 averages consecutive triplets with the rank-4 constraint that collinear centres satisfy."
        elif t.kept and t.collinear and method.virtual_cameras:
            act = "Kept, but no usable 3-view match was found for a virtual camera."
        elif t.kept:
            act = "Kept in the cover and averaged in general position."
        else:
            act = "Not used by the averaging."
        out.append(f"<p>{act}</p>")
        out.append(f"<p style='color:{style.MUTED}'>Cover: {html.escape(t.reason)}<br>Source: {html.escape(t.source)}</p>")
        out.append("<p><b>Consistency</b><br>")
        err = ("not scored (not in the cover)" if math.isnan(t.error) else
               f"{t.error:.3e} (outliers: above {t.max_error:g} and {t.bad_error_factor:g}× the cover's median)")
        res = "not averaged" if math.isnan(t.averaging_residual) else f"{t.averaging_residual:.3e}"
        out.append(f"single-triplet averaging error: {err}<br>residual after averaging ‖Y−F̂‖/‖F̂‖: {res}</p>")
        out.append(f"<p><b>3-view correspondence</b><br>{t.n_matches} tracks are seen in all three images.<br>")
        if t.match is not None:
            kind = "defines the virtual camera" if t.match_is_virtual else "the one a virtual camera would be placed at (far from the epipoles, smallest epipolar distance)"
            pts = ", ".join(f"({x:.0f}, {y:.0f})" for x, y in t.match)
            out.append(f"<span style='color:{style.ROLE['selected']}'>◯</span> track {t.match_track}: {pts} — {kind}")
        else:
            out.append("none")
        out.append("</p>")
        out.append(self._line_scale_html(t))
        out.append(self._virtual_effect_html(t))
        if t.virtual_centre is not None:
            X = t.virtual_centre
            out.append(f"<p><b>Virtual camera centre</b><br>({X[0]:.3f}, {X[1]:.3f}, {X[2]:.3f}) in the model frame</p>")
        names = [short_name(n) for n in t.names]
        legend = []
        for k in range(3):
            o1, o2 = t.others[k]
            legend.append(f"image {names[k]}: <span style='color:{style.ROLE['epipole_1']}'>✚ e({names[o1]})</span> "
                          f"<span style='color:{style.ROLE['epipole_2']}'>✚ e({names[o2]})</span>")
        out.append(f"<p style='color:{style.MUTED}'><b>Epipoles</b><br>" + "<br>".join(legend) + "</p>")
        return "".join(out)

    def _compute_without(self, result) -> None:
        if (self._without is not None and self._without[0] is result) or (self.busy and self._worker.result is result):
            return
        self._stop_worker()
        self._worker = WithoutVirtualCameras(result, self)
        self._worker.done.connect(self._without_done)
        self._worker.start()

    @property
    def busy(self) -> bool:
        """Still computing the run without virtual cameras."""
        return self._worker is not None and self._worker.isRunning()

    def _without_done(self, result, out) -> None:
        self._without = (result, out)
        if self.info is not None and self.result is result:
            self.text.setHtml(self._html(self.info))

    def _stop_worker(self) -> None:
        if self.busy:
            self._worker.requestInterruption()
            self._worker.wait(10000)

    def closeEvent(self, e):
        self._stop_worker()
        super().closeEvent(e)

    def _virtual_effect_html(self, t: explain.TripletRecord) -> str:
        """The triplet's cameras with its virtual camera and without: did the virtual cameras matter here?"""
        if t.virtual is None:
            return ""
        head = "<p><b>What the virtual cameras changed</b><br>"
        if self._without is None or self._without[0] is not self.result:
            return head + "computing the same run without virtual cameras…</p>"
        out = self._without[1]
        if isinstance(out, Exception):
            return head + f"without virtual cameras the run fails: {html.escape(str(out))}</p>"
        e = explain.virtual_effect(self.result, t, out)
        if e is None:
            return head + "without virtual cameras these three cameras are not in one model.</p>"
        rows = [f"reprojection error in these three images: {e.reprojection_px[0]:.3f} px with, "
                f"{e.reprojection_px[1]:.3f} px without"]
        if e.ratio is not None:
            a, b, c = (short_name(n) for n in t.names)
            rows.append(f"r = |{b}{c}| / |{a}{b}|: {e.ratio[0]:.4f} with, {e.ratio[1]:.4f} without")
            rows.append(f"the three cameras moved by up to {e.centre_shift:.2g} |{a}{b}| and "
                        f"{e.rotation_shift_deg:.2g}°, the two models aligned on all their cameras")
        why = ""
        if e.ratio is not None and self.result.options.solver.refine == "tracks":
            why = (f"<p style='color:{style.MUTED}'>This run re-solves the centres from all tracks after the averaging "
                   "(refine tracks), which leaves little for the virtual cameras to change; the paper's chain alone "
                   "(<code>linea reconstruct --refine none</code>) shows their own effect.</p>")
        return (head + "this run against the same run without virtual cameras, both before BA:<br>"
                + "<br>".join(rows) + "</p>" + why)

    def _line_scale_html(self, t: explain.TripletRecord) -> str:
        """Where c sits on the line, from all matches, from the virtual camera's one match, and in the model."""
        ls = explain.line_scale(self.result, t)
        if ls is None:
            return ""
        a, b, c = (short_name(n) for n in t.names)
        who = (f"virtual camera v{t.virtual}'s match" if t.match_is_virtual
               else "the match a virtual camera would use (this run built none)")
        return (f"<p><b>Scale along the line</b><br>baseline ratio r = |{b}{c}| / |{a}{b}|:<br>"
                f"r = {ls.from_matches:.4f} ± {ls.spread:.4f} from its {ls.n_matches} 3-view matches (median ± half the "
                f"interquartile range)<br>r = {ls.from_match:.4f} from {who}<br>"
                f"r = {ls.in_model:.4f} in the model ({ls.model_stage})</p>"
                f"<p style='color:{style.MUTED}'>A collinear triplet's tensors fix its line but not this ratio. "
                "Linea takes it from all the matches; a virtual camera carries one match's value.</p>")

    def _draw_overlays(self, *_):
        t = self.info
        if t is None:
            return
        sc = self.canvas.scene()
        for it in self._overlay:
            sc.removeItem(it)
        self._overlay = []
        self.drawn = {"epipoles": 0, "lines": 0, "matches": 0, "match": 0}
        add = self._overlay.append
        cols = (style.ROLE["epipole_1"], style.ROLE["epipole_2"])
        names = [short_name(n) for n in t.names]
        font = QFont()
        font.setPointSizeF(9)
        font.setBold(True)
        if self.show_matches.isChecked() and len(t.matches):
            c = QColor(style.ROLE["inlier"])
            c.setAlpha(200)
            dot = QPainterPath()
            dot.addEllipse(QPointF(0, 0), 2.4, 2.4)
            for k in range(3):
                for xy in t.matches[:, k]:
                    self._fixed(sc.addPath(dot, QPen(Qt.NoPen), QBrush(c)), self.canvas.to_scene(k, xy), 12)
            self.drawn["matches"] = len(t.matches)
        for k in range(3):
            w, h = t.sizes[k]
            rect = self.canvas.image_rect(k)
            if self.show_lines.isChecked() and t.epipolar_lines is not None:
                for q in range(2):
                    seg = clip_line(t.epipolar_lines[k, q], w, h)
                    if seg is None:
                        continue
                    c = QColor(cols[q])
                    c.setAlpha(210)
                    pen = QPen(c, 1.6 if q == 0 else 1.2)
                    pen.setCosmetic(True)
                    if q == 1:
                        pen.setStyle(Qt.DashLine)
                    p0, p1 = self.canvas.to_scene(k, seg[0]), self.canvas.to_scene(k, seg[1])
                    add(sc.addLine(p0.x(), p0.y(), p1.x(), p1.y(), pen))
                    self.drawn["lines"] += 1
            if self.show_epipoles.isChecked():
                for q in range(2):
                    xy, finite = explain.epipole_pixels(t.epipoles[k, q])
                    other = names[t.others[k][q]]
                    self._draw_epipole(k, xy, finite, w, h, rect, cols[q], f"e({other})", font, q)
                    self.drawn["epipoles"] += 1
        if t.match is not None:
            ring = QPen(QColor(style.ROLE["selected"]), 2.4)
            link = QPen(QColor(style.ROLE["selected"]), 1.2, Qt.DotLine)
            link.setCosmetic(True)
            pts = [self.canvas.to_scene(k, t.match[k]) for k in range(3)]
            for a, b in ((0, 1), (1, 2)):
                add(sc.addLine(pts[a].x(), pts[a].y(), pts[b].x(), pts[b].y(), link))
            circle = QPainterPath()
            circle.addEllipse(QPointF(0, 0), 8, 8)
            for k, p in enumerate(pts):
                self._fixed(sc.addPath(circle, ring), p, 26)
                self._label("x" + ("ᵥ" if t.match_is_virtual else ""), style.ROLE["selected"], p, 11, 8, font)
            self.drawn["match"] = 3

    def _fixed(self, item, pos: QPointF, z: float = 20):
        """Keep a marker or label at constant screen size, whatever the zoom, anchored at `pos`."""
        item.setFlag(QGraphicsItem.ItemIgnoresTransformations, True)
        item.setPos(pos)
        item.setZValue(z)
        self._overlay.append(item)
        return item

    def _label(self, text, color, pos, dx, dy, font):
        sc = self.canvas.scene()
        t = sc.addSimpleText(text, font)
        t.setBrush(QBrush(QColor(color)))
        bg = sc.addRect(t.boundingRect().adjusted(-3, -1, 3, 1), QPen(Qt.NoPen), QBrush(QColor(14, 16, 20, 200)))
        t.setParentItem(bg)
        self._fixed(bg, pos, 25)
        r = bg.rect()
        bg.setRect(r)
        bg.setTransform(bg.transform().translate(dx if dx >= 0 else dx - r.width(), dy if dy >= 0 else dy - r.height()))
        return bg

    def _draw_epipole(self, k, xy, finite, w, h, rect, color, label, font, q):
        sc = self.canvas.scene()
        c = QColor(color)
        pen = QPen(c, 2.0)
        inside = finite and 0 <= xy[0] <= w and 0 <= xy[1] <= h
        # the two epipoles of an image often coincide (that is the point): labels go to opposite sides
        dx, dy = (10, -14) if q == 0 else (-10, 14)
        if inside:
            p = self.canvas.to_scene(k, xy)
            cross = QPainterPath()
            s = 8.0 if q == 0 else 6.0
            cross.moveTo(-s, 0)
            cross.lineTo(s, 0)
            cross.moveTo(0, -s)
            cross.lineTo(0, s)
            cross.addEllipse(QPointF(0, 0), s * 0.45, s * 0.45)
            self._fixed(sc.addPath(cross, pen), p, 24)
            self._label(label, color, p, dx, dy, font)
            return
        # off the image (or at infinity): an arrow on the border towards it
        centre = np.array([w / 2, h / 2])
        d = (np.asarray(xy) - centre) if finite else np.asarray(xy)
        d = d / max(np.linalg.norm(d), 1e-12)
        tmax = min(((w / 2 - 4) / abs(d[0])) if abs(d[0]) > 1e-9 else np.inf,
                   ((h / 2 - 4) / abs(d[1])) if abs(d[1]) > 1e-9 else np.inf)
        tip = self.canvas.to_scene(k, centre + d * tmax)
        nrm = np.array([-d[1], d[0]])
        arrow = QPolygonF([QPointF(0, 0), QPointF(*(-14 * d + 6 * nrm)), QPointF(*(-14 * d - 6 * nrm))])
        self._fixed(sc.addPolygon(arrow, QPen(Qt.NoPen), QBrush(c)), tip, 24)
        where = f"({xy[0]:.0f}, {xy[1]:.0f})" if finite else "at infinity"
        self._label(f"{label} {where}", color, tip, -20 * d[0] + (10 if q == 0 else -10), -20 * d[1] + dy, font)
