"""Several images in one zoomable scene (stacked for wide images, side by side otherwise), with overlays.

Both dialogs draw matches that run from one image into another, so the
images share one QGraphicsScene and each has an offset; `to_scene(k, xy)`
maps pixel coordinates of image k into the scene. Images that cannot be
found (a COLMAP database or track file without its images) are drawn as
labelled grey frames of the right size, so the geometry still shows.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt
from PySide6.QtGui import QBrush, QColor, QFont, QImage, QPainter, QPen, QPixmap
from PySide6.QtWidgets import QGraphicsScene, QGraphicsView

from .. import style


@lru_cache(maxsize=24)
def _load(path: str, mtime: float) -> QImage:
    return QImage(path)


def load_image(path: Path | None) -> QImage | None:
    if path is None or not Path(path).is_file():
        return None
    img = _load(str(path), Path(path).stat().st_mtime)
    return None if img.isNull() else img


def image_path(result, i: int) -> Path | None:
    """Where image i of a result's input lives, if anywhere.

    Image folders know; a COLMAP database does not record its image folder,
    so look where COLMAP projects usually keep them: beside the database,
    or in an `images/` folder next to it.
    """
    inp = result.inputs
    name = inp.graph.names[i]
    folders = [inp.images_dir] if inp.images_dir is not None else []
    if inp.kind == "database":
        folders += [Path(inp.path).parent, Path(inp.path).parent / "images"]
    for folder in folders:
        p = Path(folder) / name
        if p.is_file():
            return p
    return None


def clip_line(l: np.ndarray, w: float, h: float):
    """The segment of line l = (a, b, c) (ax + by + c = 0) inside [0, w] x [0, h], or None."""
    a, b, c = map(float, l)
    pts = []
    if abs(b) > 1e-12:
        for x in (0.0, w):
            y = -(a * x + c) / b
            if -1e-6 <= y <= h + 1e-6:
                pts.append((x, y))
    if abs(a) > 1e-12:
        for y in (0.0, h):
            x = -(b * y + c) / a
            if -1e-6 <= x <= w + 1e-6:
                pts.append((x, y))
    uniq = []
    for p in pts:
        if all(abs(p[0] - q[0]) + abs(p[1] - q[1]) > 1e-6 for q in uniq):
            uniq.append(p)
    if len(uniq) < 2:
        return None
    return uniq[0], uniq[1]


class ImageCanvas(QGraphicsView):
    """Images laid out in one scene; overlays are added by the dialogs through `scene()` and `to_scene`."""

    GAP = 16.0

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setScene(QGraphicsScene(self))
        self.setRenderHints(QPainter.Antialiasing | QPainter.SmoothPixmapTransform)
        self.setBackgroundBrush(QBrush(QColor(style.BACKGROUND)))
        self.setDragMode(QGraphicsView.ScrollHandDrag)
        self.setTransformationAnchor(QGraphicsView.AnchorUnderMouse)
        self.setFrameShape(QGraphicsView.NoFrame)
        self.offsets: list[QPointF] = []
        self.sizes: list[tuple[float, float]] = []
        self.vertical = True
        self._auto_fit = True

    def set_images(self, images: list[QImage | None], sizes: np.ndarray, titles: list[str]) -> None:
        sc = self.scene()
        sc.clear()
        self.offsets, self.sizes = [], []
        sizes = np.asarray(sizes, float)
        self.vertical = bool(np.median(sizes[:, 0] / np.maximum(sizes[:, 1], 1)) > 1.5)
        x = y = 0.0
        font = QFont()
        font.setPointSizeF(9)
        font.setBold(True)
        for k, (img, (w, h), title) in enumerate(zip(images, sizes, titles)):
            off = QPointF(x, y + 22)
            self.offsets.append(off)
            self.sizes.append((w, h))
            if img is not None:
                item = sc.addPixmap(QPixmap.fromImage(img))
                item.setPos(off)
                item.setTransformationMode(Qt.SmoothTransformation)
                if img.width() and (abs(img.width() - w) > 1 or abs(img.height() - h) > 1):
                    item.setScale(w / img.width())
            else:
                sc.addRect(QRectF(off, QPointF(off.x() + w, off.y() + h)), QPen(QColor(style.BORDER)),
                           QBrush(QColor(style.SURFACE)))
                t = sc.addSimpleText("image not available", font)
                t.setBrush(QBrush(QColor(style.MUTED)))
                t.setFlag(t.GraphicsItemFlag.ItemIgnoresTransformations, True)
                t.setPos(off.x() + 8, off.y() + 8)
            t = sc.addSimpleText(title, font)
            t.setBrush(QBrush(QColor(style.TEXT)))
            t.setFlag(t.GraphicsItemFlag.ItemIgnoresTransformations, True)  # readable at any zoom
            t.setPos(off.x(), off.y())
            t.setTransform(t.transform().translate(0, -t.boundingRect().height() - 3))
            if self.vertical:
                y += h + 22 + self.GAP
            else:
                x += w + self.GAP
        self._auto_fit = True
        self.fit()

    def to_scene(self, k: int, xy) -> QPointF:
        o = self.offsets[k]
        return QPointF(o.x() + float(xy[0]), o.y() + float(xy[1]))

    def image_rect(self, k: int) -> QRectF:
        o = self.offsets[k]
        w, h = self.sizes[k]
        return QRectF(o.x(), o.y(), w, h)

    def fit(self):
        self._auto_fit = True
        r = self.scene().itemsBoundingRect()
        if not r.isEmpty():
            self.fitInView(r.adjusted(-10, -10, 10, 10), Qt.KeepAspectRatio)

    def resizeEvent(self, e):
        super().resizeEvent(e)
        if self._auto_fit:
            self.fit()

    def wheelEvent(self, e):
        f = 1.2 ** (e.angleDelta().y() / 120.0)
        self.scale(f, f)
        self._auto_fit = False
