"""View 3: the 3D result in a pyvistaqt QtInteractor.

The scene itself is drawn by `scene_build.SceneBuilder` (shared with the
off-screen PNG export). This widget adds the controls (point size, camera
size, layers, reset view, which model) and picking: a click that does not
drag selects the camera (or virtual camera) whose centre projects nearest
to the cursor. We project the centres ourselves instead of asking a VTK
picker, so a frustum drawn as thin lines is as easy to hit as a fat one.
"""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QComboBox, QGridLayout, QHBoxLayout, QLabel, QPushButton, QSlider, QToolButton, QVBoxLayout,
                               QWidget)

from core.methods import METHODS

from .. import style
from ..icons import qicon
from ..scene_build import SceneBuilder, SceneOptions, scene_data
from .panel import ViewPanel, legend_label


class SceneView(QWidget):
    def __init__(self, selection, parent=None):
        super().__init__(parent)
        from pyvistaqt import QtInteractor

        self.selection = selection
        body = QWidget()
        self.plotter = QtInteractor(body, auto_update=False)
        self.plotter.set_background(style.BACKGROUND)
        self.plotter.enable_trackball_style()
        self.builder = SceneBuilder(self.plotter)
        self.result = None
        self._press = None

        self.model_box = QComboBox()
        self.model_box.setToolTip("Several models when the viewing graph falls apart: pick the one to show")
        self.model_box.currentIndexChanged.connect(self._model_changed)
        self.model_box.setVisible(False)
        reset = QToolButton(icon=qicon("reset-view"), autoRaise=True)
        reset.setToolTip("Reset the view: frame the cameras and points from above (across the path in a wide view, along it in a tall one)")
        reset.clicked.connect(self.reset_view)

        self.point_size = QSlider(Qt.Horizontal, minimum=1, maximum=12, value=int(SceneOptions.point_size))
        self.point_size.setToolTip("Point size in pixels")
        self.point_size.valueChanged.connect(self._point_size)
        self.camera_size = QSlider(Qt.Horizontal, minimum=1, maximum=60, value=10)
        self.camera_size.setToolTip("Camera (frustum) size, relative to the spacing of the cameras")
        self.camera_size.sliderReleased.connect(self._rebuild_keep_view)
        self.camera_size.valueChanged.connect(lambda _: None if self.camera_size.isSliderDown() else self._rebuild_keep_view())
        self.toggles = {}
        for key, label, tip in (("points", "Points", "Show the triangulated points in their colours"),
                                ("cameras", "Cameras", "Show the camera frusta, coloured by role"),
                                ("path", "Path", "Show the camera path: the centres joined in image order"),
                                ("virtual", "Virtual", "Show the virtual cameras (violet octahedra)"),
                                ("far", "Far", "Also show far points (near the focus of expansion of a "
                                                      "forward-moving camera, points can be triangulated very far away)")):
            b = QPushButton(label, checkable=True, checked=key != "far")
            b.setToolTip(tip)
            b.toggled.connect(self._rebuild_keep_view)
            self.toggles[key] = b
        controls = QWidget()
        controls.setObjectName("sceneControls")
        grid = QGridLayout(controls)
        grid.setContentsMargins(8, 4, 8, 4)
        grid.setHorizontalSpacing(6)
        grid.setVerticalSpacing(2)
        row = QHBoxLayout()
        row.setSpacing(4)
        for key in ("points", "cameras", "path", "virtual", "far"):
            self.toggles[key].setObjectName("chip")
            row.addWidget(self.toggles[key])
        row.addStretch(1)
        grid.addLayout(row, 0, 0, 1, 4)
        for col, (text, slider) in enumerate((("Point size", self.point_size), ("Camera size", self.camera_size))):
            lab = QLabel(text)
            lab.setObjectName("muted")
            lab.setToolTip(slider.toolTip())
            grid.addWidget(lab, 1, 2 * col)
            grid.addWidget(slider, 1, 2 * col + 1)
            slider.setMinimumWidth(40)
            grid.setColumnStretch(2 * col + 1, 1)
        inner = QVBoxLayout(body)
        inner.setContentsMargins(0, 0, 0, 0)
        inner.setSpacing(0)
        inner.addWidget(self.plotter.interactor, 1)
        inner.addWidget(controls)
        legend = legend_label([("dot", style.ROLE["normal"], "camera"), ("dot", style.ROLE["collinear"], "in a collinear triplet"),
                               ("diamond", style.ROLE["virtual"], "virtual"), ("line", style.ROLE["path"], "path"),
                               ("dot", style.ROLE["selected"], "selected")])
        self.panel = ViewPanel("3D result", body, legend, [self.model_box, reset])
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.panel)
        self._placeholder = self.plotter.add_text("Run the pipeline to see the reconstruction.", position="upper_left",
                                                  font_size=10, color=style.MUTED, name="placeholder")

        iren = self.plotter.iren
        iren.add_observer("LeftButtonPressEvent", self._on_press)
        iren.add_observer("LeftButtonReleaseEvent", self._on_release)
        selection.changed.connect(self._selection_changed)

    # ------------------------------------------------------------------
    def set_result(self, result) -> None:
        self.result = result
        self.model_box.blockSignals(True)
        self.model_box.clear()
        if result is not None:
            for k, m in enumerate(result.models):
                self.model_box.addItem(f"Model {k + 1}: {m.n_registered} cameras", k)
        self.model_box.setVisible(result is not None and len(result.models) > 1)
        self.model_box.blockSignals(False)
        if result is not None:  # a path joins frames of a sequence; for an unordered photo set it means nothing
            seq = result.options.frontend.pairing == "sequential" or METHODS[result.cover.method].rank4
            b = self.toggles["path"]
            b.blockSignals(True)
            b.setChecked(seq)
            b.blockSignals(False)
        self._build(reset=True)

    def clear(self):
        self.set_result(None)

    def reset_view(self):
        self.builder.reset_view()

    def options(self) -> SceneOptions:
        t = self.toggles
        return SceneOptions(point_size=float(self.point_size.value()), camera_scale=self.camera_size.value() / 10.0,
                            show_points=t["points"].isChecked(), show_cameras=t["cameras"].isChecked(),
                            show_path=t["path"].isChecked(), show_virtual=t["virtual"].isChecked(),
                            hide_far_points=not t["far"].isChecked())

    @property
    def n_cameras(self) -> int:
        return 0 if self.builder.data is None else len(self.builder.data.ids)

    @property
    def n_points(self) -> int:
        return 0 if self.builder.data is None else len(self.builder.data.points)

    def camera_display_pos(self, i: int):
        """Widget (Qt, top-left origin, logical pixels) position of camera i's centre."""
        w, h = self.plotter.interactor.width(), self.plotter.interactor.height()
        ids, xy, _, _ = self.builder.display_positions(w, h)
        k = list(ids).index(i)
        return xy[k]

    def pick(self, x: float, y: float):
        """Select what lies under widget point (x, y): a camera, or a virtual camera's triplet."""
        w, h = self.plotter.interactor.width(), self.plotter.interactor.height()
        hit = self.builder.pick(x, y, w, h)
        if hit is None:
            return None
        kind, key = hit
        if kind == "camera":
            self.selection.select_camera(key, "scene")
        else:
            k = self.builder.data.virtual_triplet.get(key)
            if k is not None:
                self.selection.select_triplet(k, "scene")
        return hit

    def screenshot_image(self):
        """The rendered scene as a QImage (the interactor framebuffer)."""
        self.plotter.render()
        return self.plotter.interactor.grabFramebuffer()

    # ------------------------------------------------------------------
    def _build(self, reset: bool):
        if self.result is None or not self.result.models:
            self.builder.clear()
            self._show_placeholder(True)
            self.panel.set_subtitle("")
            self.plotter.render()
            return
        self._show_placeholder(False)
        k = self.model_box.currentData() or 0
        data = scene_data(self.result, k)
        self.builder.build(data, self.options(), reset_view=reset)
        self._selection_changed()
        near = int(data.near_points().sum()) if len(data.points) else 0
        shown = len(data.points) if self.toggles["far"].isChecked() else near
        m = self.result.models[k]
        v = self.result.averaged.virtual
        if len(data.virtual_nodes) or v is None:
            virt = f"{len(data.virtual_nodes)} virtual"
        else:  # core places virtual cameras in 3D only on the calibrated path
            virt = f"{v.n} virtual (not placed: uncalibrated)"
        self.panel.set_subtitle(f"{m.n_registered} cameras · {shown:,} of {len(data.points):,} points"
                                f" · {virt} · {m.mean_reprojection_error():.2f} px (inliers)")

    def _show_placeholder(self, on: bool):
        self._placeholder.SetVisibility(on)

    def _rebuild_keep_view(self, *_):
        if self.result is None:
            return
        pos = self.plotter.camera_position
        self._build(reset=False)
        self.plotter.camera_position = pos
        self.plotter.render()

    def _point_size(self, v):
        a = self.builder.actors.get("points")
        if a is not None:
            a.GetProperty().SetPointSize(float(v))
            self.builder.options.point_size = float(v)
            self.plotter.render()

    def _model_changed(self, _):
        self._build(reset=True)

    def _selection_changed(self):
        sel = self.selection
        related = set()
        if sel.triplet is not None and self.result is not None and sel.triplet < len(self.result.cover.triplets):
            related = set(map(int, self.result.cover.triplets[sel.triplet]))
        self.builder.set_selection(sel.camera, related, sel.triplet)

    def _event_pos(self):
        """The interactor's event position in Qt widget coordinates (VTK's origin is bottom-left, in device pixels)."""
        x, y = self.plotter.iren.interactor.GetEventPosition()
        ratio = self.plotter.interactor.devicePixelRatioF() or 1.0
        h = self.plotter.interactor.height()
        return x / ratio, h - y / ratio

    def _on_press(self, *_):
        self._press = self._event_pos()

    def _on_release(self, *_):
        if self._press is None:
            return
        x, y = self._event_pos()
        moved = abs(x - self._press[0]) + abs(y - self._press[1])
        self._press = None
        if moved <= 4:
            if self.pick(x, y) is None:
                pass  # a click on empty space keeps the selection: rotating often starts with a stray click
