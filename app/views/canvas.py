"""A zoomable, pannable QGraphicsView for the two graph views, and their node and edge items.

Nodes ignore the view transform (they keep their pixel size when zooming,
so a graph of 300 triplets stays legible) and edges use cosmetic pens (pixel
widths); zooming spreads the layout instead of inflating the dots. The view
refits on resize until the user zooms or pans, then keeps their framing.
"""

from __future__ import annotations

from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QBrush, QColor, QFont, QPainter, QPainterPath, QPainterPathStroker, QPen, QPolygonF
from PySide6.QtWidgets import (QGraphicsEllipseItem, QGraphicsItem, QGraphicsPathItem, QGraphicsRectItem, QGraphicsScene,
                               QGraphicsSimpleTextItem, QGraphicsView)

from .. import style

SCENE_SIZE = 1000.0  # layouts (unit box) are scaled to this many scene units


def qcolor(c: str, alpha: int = 255) -> QColor:
    q = QColor(c)
    q.setAlpha(alpha)
    return q


class _HoverRestyle:
    """Nodes and edges both redraw themselves when the pointer enters or leaves them."""

    def hoverEnterEvent(self, e):
        self._hover = True
        self._restyle()
        super().hoverEnterEvent(e)

    def hoverLeaveEvent(self, e):
        self._hover = False
        self._restyle()
        super().hoverLeaveEvent(e)


class NodeItem(_HoverRestyle, QGraphicsEllipseItem):
    """A round node of fixed pixel size with an optional label; `key` says what it stands for."""

    def __init__(self, key, radius: float, color: str, label: str = "", alpha: int = 255, tooltip: str = "",
                 shape: str = "circle"):
        super().__init__(-radius, -radius, 2 * radius, 2 * radius)
        self.key = key
        self.radius = radius
        self.base_color = color
        self.alpha = alpha
        self.shape_kind = shape
        self.setFlag(QGraphicsItem.ItemIgnoresTransformations, True)
        self.setAcceptHoverEvents(True)
        self.setToolTip(tooltip)
        self.setZValue(10)
        self._hover = False
        self.state = ""  # "", "selected", "related", "marked", "dim"
        self.badge = None  # a small child node on the upper right (the cover's virtual cameras)
        self.label = None
        if label:
            self.label = QGraphicsSimpleTextItem(label, self)
            f = QFont()
            f.setPointSizeF(7.5)
            self.label.setFont(f)
            self.label.setBrush(QBrush(qcolor(style.TEXT, max(alpha, 140))))
            # a backing in the canvas colour keeps the label legible over the edges that cross it
            backing = QGraphicsRectItem(self.label.boundingRect().adjusted(-1.5, 0, 1.5, 0), self.label)
            backing.setFlag(QGraphicsItem.ItemStacksBehindParent, True)
            backing.setBrush(QBrush(qcolor(style.BACKGROUND, 200)))
            backing.setPen(Qt.NoPen)
            self.place_label("below")
        self._restyle()

    def place_badge(self) -> None:
        if self.badge is not None:
            r = self.radius
            self.badge.setPos(0.8 * r + 0.6 * self.badge.radius, -0.8 * r - 0.6 * self.badge.radius)
            self.badge.setZValue(1)

    def place_label(self, side: str) -> None:
        """Put the label below the node, or to its left (for a vertical sequence)."""
        if self.label is None:
            return
        r = self.label.boundingRect()
        if side == "left":
            self.label.setPos(-self.radius - 3 - r.width(), -r.height() / 2)
        else:
            self.label.setPos(-r.width() / 2, self.radius + 1)

    def set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self._restyle()

    def set_radius(self, r: float) -> None:
        """Resize (pixels): crowded rows of a large cover shrink their nodes instead of overlapping."""
        if abs(r - self.radius) > 0.05:
            self.prepareGeometryChange()
            self.radius = r
            self.setRect(-r, -r, 2 * r, 2 * r)
            if self.label is not None:
                self.place_label("below")

    def _restyle(self):
        fill = qcolor(self.base_color, self.alpha if self.state != "dim" else max(self.alpha // 4, 30))
        if self.label is not None:
            self.label.setBrush(QBrush(qcolor(style.TEXT, 70 if self.state == "dim" else max(self.alpha, 140))))
        if self.state == "dim":
            pen = QPen(qcolor("#0d0f12", 60), 1.0)
        elif self.state == "selected":
            pen = QPen(qcolor(style.ROLE["selected"]), 3.0)
        elif self.state == "related":
            pen = QPen(qcolor(style.ROLE["related"]), 3.0)
        elif self.state == "marked":
            pen = QPen(qcolor(style.ROLE["selected"]), 2.5)
        elif self._hover:
            pen = QPen(qcolor("#ffffff"), 2.0)
        else:
            pen = QPen(qcolor("#0d0f12", min(self.alpha, 200)), 1.2)
        self.setPen(pen)
        self.setBrush(QBrush(fill))
        self.setZValue({"selected": 30, "related": 20, "marked": 20, "dim": 5}.get(self.state, 10))

    def paint(self, painter, option, widget=None):
        painter.setRenderHint(QPainter.Antialiasing)
        painter.setPen(self.pen())
        painter.setBrush(self.brush())
        r = self.radius
        if self.shape_kind == "diamond":
            painter.drawPolygon(QPolygonF([QPointF(0, -r * 1.25), QPointF(r * 1.1, 0), QPointF(0, r * 1.25),
                                           QPointF(-r * 1.1, 0)]))
        else:
            painter.drawEllipse(QRectF(-r, -r, 2 * r, 2 * r))


class EdgeItem(_HoverRestyle, QGraphicsPathItem):
    """A straight or bent edge with a cosmetic pen and a wide invisible hover band (thin edges stay easy to hover).

    `bend` moves the midpoint of the curve sideways (scene units, to the left of p -> q), so the many
    overlapping edges of a sequence can be drawn as arcs.
    """

    def __init__(self, key, p: QPointF, q: QPointF, color: str, width: float, alpha: int = 255, tooltip: str = "",
                 dashed: bool = False, hoverable: bool = True, bend: float = 0.0):
        super().__init__()
        self.key = key
        self.p, self.q = QPointF(p), QPointF(q)
        path = QPainterPath(self.p)
        if abs(bend) > 1e-9:
            d = self.q - self.p
            ln = max((d.x() ** 2 + d.y() ** 2) ** 0.5, 1e-9)
            n = QPointF(d.y() / ln, -d.x() / ln)
            mid = (self.p + self.q) / 2
            path.quadTo(mid + n * (2.0 * bend), self.q)  # the curve's midpoint lies `bend` off the chord
            self.mid = mid + n * bend
        else:
            path.lineTo(self.q)
            self.mid = (self.p + self.q) / 2
        self.setPath(path)
        self.base_color = color
        self.base_width = width
        self.alpha = alpha
        self.dashed = dashed
        self.state = ""
        self._hover = False
        self.setToolTip(tooltip)
        self.setAcceptHoverEvents(hoverable)
        self.setBrush(Qt.NoBrush)
        self.setZValue(1)
        self._restyle()

    def set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self._restyle()

    def _restyle(self):
        if self.state == "selected" or self._hover:
            pen = QPen(qcolor(style.ROLE["selected"] if self.state == "selected" else "#ffffff"), self.base_width + 2)
            z = 5
        elif self.state == "related":
            pen = QPen(qcolor(style.ROLE["related"]), self.base_width + 1.5)
            z = 4
        elif self.state == "incident":
            pen = QPen(qcolor(style.ROLE["selected"], 190), self.base_width + 0.5)
            z = 3
        elif self.state == "dim":
            pen = QPen(qcolor(self.base_color, max(self.alpha // 5, 20)), self.base_width)
            z = 0.5
        else:
            pen = QPen(qcolor(self.base_color, self.alpha), self.base_width)
            z = 1 + self.base_width / 10
        pen.setCosmetic(True)
        pen.setCapStyle(Qt.RoundCap)
        if self.dashed:
            pen.setStyle(Qt.DashLine)
        self.setPen(pen)
        self.setZValue(z)

    def shape(self):
        view_scale = 1.0
        sc = self.scene()
        if sc is not None and sc.views():
            view_scale = max(sc.views()[0].transform().m11(), 1e-6)
        s = QPainterPathStroker()
        s.setWidth(10.0 / view_scale)  # 10 px wide hover band whatever the zoom
        return s.createStroke(self.path())


class GraphCanvas(QGraphicsView):
    """Zoom (wheel), pan (drag), click -> `item_clicked(item or None)`, placeholder text when empty."""

    item_clicked = Signal(object)
    view_changed = Signal()  # zoom or fit: views may show or hide labels

    def __init__(self, placeholder: str = "", parent=None):
        super().__init__(parent)
        self.setScene(QGraphicsScene(self))
        self.setRenderHints(QPainter.Antialiasing | QPainter.TextAntialiasing)
        self.setBackgroundBrush(QBrush(qcolor(style.BACKGROUND)))
        self.setDragMode(QGraphicsView.ScrollHandDrag)
        self.setTransformationAnchor(QGraphicsView.AnchorUnderMouse)
        self.setViewportUpdateMode(QGraphicsView.SmartViewportUpdate)
        self.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        self.setVerticalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        self.setFrameShape(QGraphicsView.NoFrame)
        self.setMinimumSize(160, 120)
        self.placeholder = placeholder
        self._auto_fit = True
        self._press = None

    def clear_scene(self):
        self.scene().clear()
        self._auto_fit = True
        # all of it: clearing exposes only the old items' area, and a repaint of that alone drew a middle
        # slice of the placeholder ("n image folder and pres")
        self.viewport().update()

    def set_placeholder(self, text: str) -> None:
        """The text shown while the scene is empty (it says what to do next)."""
        self.placeholder = text
        self.viewport().update()

    def fit(self):
        """Frame everything (and go back to refitting on resize)."""
        self._auto_fit = True
        r = self.scene().itemsBoundingRect()
        if r.isEmpty():
            return
        pad = 60.0
        self.setSceneRect(r.adjusted(-4 * pad, -4 * pad, 4 * pad, 4 * pad))
        self.fitInView(r.adjusted(-pad, -pad, pad, pad), Qt.KeepAspectRatio)
        self.view_changed.emit()

    def resizeEvent(self, e):
        super().resizeEvent(e)
        if self._auto_fit:
            self.fit()

    def wheelEvent(self, e):
        factor = 1.2 ** (e.angleDelta().y() / 120.0)
        self.scale(factor, factor)
        self._auto_fit = False
        self.view_changed.emit()

    def mousePressEvent(self, e):
        self._press = e.position().toPoint()
        super().mousePressEvent(e)

    def mouseReleaseEvent(self, e):
        super().mouseReleaseEvent(e)
        if e.button() != Qt.LeftButton or self._press is None:
            return
        moved = (e.position().toPoint() - self._press).manhattanLength()
        self._press = None
        if moved > 4:
            self._auto_fit = False
            return
        item = self.itemAt(e.position().toPoint())
        while item is not None and not isinstance(item, (NodeItem, EdgeItem)):
            item = item.parentItem()
        self.item_clicked.emit(item)

    def drawForeground(self, painter, rect):
        if self.placeholder and not self.scene().items():
            painter.save()
            painter.resetTransform()
            painter.setPen(qcolor(style.MUTED))
            f = painter.font()
            f.setPointSizeF(11)
            painter.setFont(f)
            painter.drawText(self.viewport().rect(), Qt.AlignCenter | Qt.TextWordWrap, self.placeholder)
            painter.restore()

    def map_item_to_viewport(self, item):
        """Viewport position (QPoint) of an item's origin (for tests and screenshots)."""
        return self.mapFromScene(item.scenePos())


def to_scene(xy) -> QPointF:
    return QPointF(float(xy[0]) * SCENE_SIZE, float(xy[1]) * SCENE_SIZE)
