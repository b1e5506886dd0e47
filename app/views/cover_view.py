"""View 2: the triplet cover as a graph. A node per triplet, an edge where two share two cameras.

Kept collinear triplets are orange, kept triplets in general position blue,
and triplets that were considered but dropped are faded (toggle). Each
virtual camera is a violet diamond tied to the collinear triplet it was
built for. Clicking a triplet (or its virtual camera) selects it and asks
for the triplet inspector (`triplet_clicked`).

Layout: "sequence" puts triplet (a, b, c) at x = mean index, y = span, which
reads like a timeline for image sequences (and is one-to-one); "spring"
suits unordered collections.
"""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QComboBox, QPushButton, QToolButton, QVBoxLayout, QWidget

from core import explain
from core.methods import METHODS

from .. import layout, style
from ..icons import qicon
from .canvas import EdgeItem, GraphCanvas, NodeItem, to_scene
from .graph_view import short_names
from .panel import ViewPanel, legend_label

LABEL_LIMIT = 400  # above this many triplets of a kind (kept, all shown), their labels are only in tooltips


class CoverView(QWidget):
    triplet_clicked = Signal(int)

    def __init__(self, selection, parent=None):
        super().__init__(parent)
        self.selection = selection
        self.canvas = GraphCanvas("Triplet cover\n\nRun the pipeline to see which triplets are collinear.")
        self.layout_mode = QComboBox()
        self.layout_mode.addItem("Sequence", "sequence")
        self.layout_mode.addItem("Spring", "spring")
        self.layout_mode.setToolTip("Sequence: triplet (a, b, c) at x = mean image index, y = span c − a "
                                    "(consecutive triplets on the bottom row). Spring: a force layout of the cover graph.")
        self.layout_mode.currentIndexChanged.connect(lambda _: self._rebuild())
        self.show_dropped = QPushButton("Dropped")
        self.show_dropped.setObjectName("chip")  # a toggle like the 3D view's layers, and as compact
        self.show_dropped.setCheckable(True)
        self.show_dropped.setChecked(True)
        self.show_dropped.setToolTip("Also show the triplets that were considered but left out of the cover (faded)")
        self.show_dropped.toggled.connect(lambda _: self._rebuild())
        fit = QToolButton(icon=qicon("fit"), autoRaise=True)
        fit.setToolTip("Fit the whole cover in the view")
        fit.clicked.connect(self.canvas.fit)
        legend = legend_label([("dot", style.ROLE["collinear"], "collinear"), ("dot", style.ROLE["normal"], "general position"),
                               ("faded", style.ROLE["dropped"], "dropped"), ("diamond", style.ROLE["virtual"], "virtual camera")])
        self.panel = ViewPanel("Triplet cover", self.canvas, legend, [self.layout_mode, self.show_dropped, fit])
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.panel)
        self.result = None
        self.nodes: dict[int, NodeItem] = {}
        self.virtual_nodes: dict[int, NodeItem] = {}  # cover triplet index -> its virtual camera's diamond
        self.edges: list[EdgeItem] = []
        self._adjacency = np.zeros((0, 2), int)
        self.canvas.item_clicked.connect(self._clicked)
        self.canvas.view_changed.connect(self._update_labels)
        selection.changed.connect(self._update_highlight)

    # ------------------------------------------------------------------
    def set_result(self, result) -> None:
        self.result = result
        self._adjacency = np.zeros((0, 2), int) if result is None else explain.cover_edges(result)
        if result is not None:
            seq = result.options.frontend.pairing == "sequential" or METHODS[result.cover.method].rank4
            self.layout_mode.blockSignals(True)
            self.layout_mode.setCurrentIndex(0 if seq else 1)
            self.layout_mode.blockSignals(False)
        self._rebuild()

    def clear(self):
        self.set_result(None)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    def triplet_viewport_pos(self, k: int):
        return self.canvas.map_item_to_viewport(self.nodes[k])

    def node_role(self, k: int) -> str:
        c = self.result.cover
        if not c.kept[k]:
            return "dropped"
        return "collinear" if c.collinear[k] else "normal"

    # ------------------------------------------------------------------
    def _shown(self) -> np.ndarray:
        c = self.result.cover
        return np.ones(len(c.triplets), bool) if self.show_dropped.isChecked() else c.kept.copy()

    def _positions(self, shown: np.ndarray) -> np.ndarray:
        c = self.result.cover
        idx = np.flatnonzero(shown)
        seq = layout.sequence_layout_triplets(c.triplets[idx])
        if self.layout_mode.currentData() == "sequence":
            return self._compress_rows(seq, c.kept[idx])
        remap = -np.ones(len(c.triplets), int)
        remap[idx] = np.arange(len(idx))
        adj = self._adjacency
        adj = adj[(remap[adj[:, 0]] >= 0) & (remap[adj[:, 1]] >= 0)] if len(adj) else adj
        w = np.where(c.kept[adj[:, 0]] & c.kept[adj[:, 1]], 1.0, 0.2) if len(adj) else None
        return layout.spring_layout(len(idx), remap[adj] if len(adj) else adj, w, iterations=200, init=seq, seed=0)

    @staticmethod
    def _compress_rows(pos: np.ndarray, kept: np.ndarray) -> np.ndarray:
        """Rows that hold only dropped triplets get a third of the height, so the cover itself has room."""
        if len(pos) == 0:
            return pos
        ys = np.unique(np.round(pos[:, 1], 9))[::-1]  # bottom row first (screen y grows downwards)
        row = np.searchsorted(-ys, -np.round(pos[:, 1], 9))
        has_kept = np.zeros(len(ys), bool)
        np.logical_or.at(has_kept, row, kept)
        step = np.where(has_kept, 1.0, 0.33)
        level = np.r_[0.0, np.cumsum(step[:-1])]
        out = pos.copy()
        out[:, 1] = -level[row] * min(0.12, 0.7 / max(level[-1], 1.0))
        return out

    def _rebuild(self):
        self.canvas.clear_scene()
        self.nodes, self.virtual_nodes, self.edges = {}, {}, []
        r = self.result
        if r is None:
            self.panel.set_subtitle("")
            return
        c = r.cover
        g = r.inputs.graph
        shown = self._shown()
        idx = np.flatnonzero(shown)
        pos = np.zeros((len(c.triplets), 2))
        pos[idx] = self._positions(shown)
        sc = self.canvas.scene()
        adj = self._adjacency
        for a, b in adj:
            if not (shown[a] and shown[b]):
                continue
            both = c.kept[a] and c.kept[b]
            e = EdgeItem((int(a), int(b)), to_scene(pos[a]), to_scene(pos[b]),
                         "#6d7a91" if both else style.ROLE["dropped"], 1.4 if both else 0.8,
                         alpha=200 if both else 70, hoverable=False)
            sc.addItem(e)
            self.edges.append(e)
        vmap = explain.virtual_of_triplet(r)
        res = explain.triplet_averaging_residuals(r)
        n_kept = int(c.kept[idx].sum())
        labels = np.where(c.kept[idx], n_kept <= LABEL_LIMIT, len(idx) <= LABEL_LIMIT)  # kept ones first
        short = short_names(g.names)
        for k, labelled in zip(idx, labels):
            role = self.node_role(k)
            a_, b_, c_ = (int(x) for x in c.triplets[k])
            names = " · ".join(short[x] for x in (a_, b_, c_))
            tip = (f"<b>Triplet {k}: {g.names[a_]}, {g.names[b_]}, {g.names[c_]}</b><br>"
                   f"{'collinear' if c.collinear[k] else 'general position'} (max |cos| {c.angle_cos[k]:.5f}, "
                   f"threshold {c.options.angle_cos_threshold})<br>{c.reason[k]}")
            if not np.isnan(res[k]):
                tip += f"<br>residual after averaging {res[k]:.2e}"
            if k in vmap:
                tip += f"<br>virtual camera v{vmap[k]}"
            tip += "<br><i>click to inspect</i>"
            kept = bool(c.kept[k])
            node = NodeItem(int(k), 7.0 if kept else 4.0, style.ROLE[role], names if labelled else "",
                            alpha=255 if kept else 80, tooltip=tip)
            node.setPos(to_scene(pos[k]))
            sc.addItem(node)
            self.nodes[int(k)] = node
            if k in vmap:  # the virtual camera is a badge on its triplet: same place at any zoom
                v = vmap[k]
                d = NodeItem(("virtual", int(k)), 4.5, style.ROLE["virtual"], "", tooltip=(
                    f"<b>Virtual camera v{v}</b> (node {g.n_images + v})<br>built for collinear triplet {k}: "
                    f"{g.names[a_]}, {g.names[b_]}, {g.names[c_]}<br><i>click to inspect the triplet</i>"), shape="diamond")
                d.setParentItem(node)
                d.setFlag(d.GraphicsItemFlag.ItemIgnoresTransformations, False)  # the parent already does
                node.badge = d
                node.place_badge()
                self.virtual_nodes[int(k)] = d
        s = c.summary()
        nv = 0 if r.averaged.virtual is None else r.averaged.virtual.n
        self.panel.set_subtitle(f"{c.method} · {s['total']} kept ({s['collinear']} collinear) of {s['considered']}"
                                f" · {nv} virtual camera{'s' * (nv != 1)}")
        self.canvas.fit()
        self._update_labels()
        self._update_highlight()

    def _update_labels(self):
        """Shrink nodes that would overlap their neighbours, then label as many as fit."""
        if not self.nodes:
            return
        scale = self.canvas.transform().m11()
        nodes = list(self.nodes.values())
        kept = self.result.cover.kept
        xy = np.array([[n.pos().x(), n.pos().y()] for n in nodes]) * scale
        if self.layout_mode.currentData() == "sequence":  # nodes in rows: the closest pair of a row sets its size
            gap = np.full(len(nodes), 1e9)
            rows = np.round(xy[:, 1], 1)
            for y in np.unique(rows):
                row = np.flatnonzero(rows == y)
                if len(row) > 1:
                    gap[row] = np.diff(np.sort(xy[row, 0])).min()
        elif len(nodes) > 1:
            d = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
            np.fill_diagonal(d, np.inf)
            gap = d.min(axis=1)
        else:
            gap = np.full(len(nodes), 1e9)
        for n, g in zip(nodes, gap):
            n.set_radius(float(np.clip(0.42 * g, 2.5, 7.0 if kept[n.key] else 4.0)))
            d = self.virtual_nodes.get(n.key)
            if d is not None:
                d.set_radius(float(np.clip(0.3 * g, 2.5, 4.5)))
                n.place_badge()
        self._place_labels(nodes, xy, np.array([kept[n.key] for n in nodes]))

    @staticmethod
    def _place_labels(nodes: list, xy: np.ndarray, first: np.ndarray) -> None:
        """Show a label where it covers no other node and no label already shown: the `first` nodes (kept
        triplets) first, then in reading order. At the default zoom a crowded row shows every second or
        third label, and zooming in shows the rest (a hidden label is always in the node's tooltip)."""
        radius = np.array([n.radius for n in nodes])
        boxes = np.zeros((0, 4))
        order = sorted(range(len(nodes)), key=lambda i: (not first[i], xy[i, 1], xy[i, 0]))
        for i in order:
            label = nodes[i].label
            if label is None:
                continue
            b, o = label.boundingRect(), label.pos()
            x0, y0 = xy[i, 0] + o.x(), xy[i, 1] + o.y()
            x1, y1 = x0 + b.width(), y0 + b.height()
            covers = ((xy[:, 0] + radius > x0) & (xy[:, 0] - radius < x1)
                      & (xy[:, 1] + radius > y0) & (xy[:, 1] - radius < y1))
            covers[i] = False
            overlaps = ((boxes[:, 0] < x1 + 8) & (boxes[:, 2] > x0 - 8) & (boxes[:, 1] < y1) & (boxes[:, 3] > y0))
            fits = not covers.any() and not overlaps.any()
            label.setVisible(bool(fits))
            if fits:
                boxes = np.vstack([boxes, [x0, y0, x1, y1]])

    def _update_highlight(self):
        if self.result is None:
            return
        sel = self.selection
        tri = self.result.cover.triplets
        neighbours = set()
        if sel.triplet is not None and len(self._adjacency):
            a = self._adjacency
            neighbours = set(a[a[:, 0] == sel.triplet, 1].tolist()) | set(a[a[:, 1] == sel.triplet, 0].tolist())
        for k, node in self.nodes.items():
            if k in neighbours:
                node.set_state("marked")
            elif sel.triplet == k:
                node.set_state("selected")
            elif sel.camera is not None and sel.camera in tri[k] and self.result.cover.kept[k]:
                node.set_state("marked")
            elif sel.camera is not None or sel.triplet is not None:
                node.set_state("dim")
            else:
                node.set_state("")
        for k, d in self.virtual_nodes.items():
            d.set_state("selected" if sel.triplet == k else self.nodes[k].state if self.nodes[k].state == "dim" else "")
        for e in self.edges:
            a, b = e.key
            e.set_state("related" if sel.triplet in (a, b) else "")

    def _clicked(self, item):
        if isinstance(item, NodeItem):
            k = item.key[1] if isinstance(item.key, tuple) else item.key
            self.selection.select_triplet(int(k), "cover")
            self.triplet_clicked.emit(int(k))
        elif item is None:
            self.selection.clear()
