"""View 1: the viewing graph. Cameras are nodes, verified pairs are edges.

Edge width and colour grow with the pair's inlier count (log scale). Hover
shows a pair's inliers and its tensor residual after averaging; clicking an
edge asks for the match viewer (`pair_clicked`); clicking a node selects
that camera everywhere. Nodes are placed by a spring layout or, once there
is a reconstruction, by the cameras' positions seen from above.
"""

from __future__ import annotations

import math
import os

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QComboBox, QToolButton, QVBoxLayout, QWidget

from core import explain

from .. import layout, style
from ..icons import qicon
from .canvas import SCENE_SIZE, EdgeItem, GraphCanvas, NodeItem, to_scene
from .panel import ViewPanel, legend_label

LAYOUTS = (("sequence", "Sequence"), ("spring", "Spring"), ("positions", "Positions"))


def short_name(name: str) -> str:
    """A node label: frame numbers without leading zeros, else the end of the file stem."""
    stem = name.rsplit(".", 1)[0]
    if stem.isdigit():
        return stem.lstrip("0") or "0"
    return stem if len(stem) <= 10 else "…" + stem[-9:]


def short_names(names: list[str]) -> list[str]:
    """Node labels for a set of images: their numbers when all are numbered alike ("cam0007.png" -> "7",
    KITTI's "000007.png" -> "7"), else `short_name` of each."""
    stems = [n.rsplit(".", 1)[0] for n in names]
    prefix = os.path.commonprefix(stems).rstrip("0123456789")
    rest = [s[len(prefix):] for s in stems]
    if rest and all(r.isdigit() for r in rest):
        return [r.lstrip("0") or "0" for r in rest]
    return [short_name(n) for n in names]


def pair_tooltip(p: explain.PairRecord) -> str:
    put = f" of {p.n_putative} putative matches" if p.n_putative is not None else ""
    res = ("not averaged (no triplet of the cover uses this pair)" if math.isnan(p.residual)
           else f"{p.residual:.4f} (‖Y − F̂‖ of unit tensors, after averaging)")
    return (f"<b>{p.names[0]} — {p.names[1]}</b><br>{p.n_inliers} inliers{put}<br>"
            f"tensor residual: {res}<br><i>click to view the matches</i>")


class GraphView(QWidget):
    """The viewing graph of the current result (or of the inputs, before any result)."""

    pair_clicked = Signal(int)

    def __init__(self, selection, parent=None):
        super().__init__(parent)
        self.selection = selection
        self.canvas = GraphCanvas("Viewing graph\n\nOpen an image folder and press Run.")
        self.layout_mode = QComboBox()
        for key, label in LAYOUTS:
            self.layout_mode.addItem(label, key)
        self.layout_mode.setToolTip("Sequence: cameras in image order on a line, pairs as arcs (the longer the "
                                    "arc, the further apart the frames). Spring: a force layout of the graph. "
                                    "Camera positions: the reconstructed centres seen from above.")
        self.layout_mode.currentIndexChanged.connect(self._mode_picked)
        self._auto_mode = True  # pick the layout from the input until the user picks one
        fit = QToolButton(icon=qicon("fit"), autoRaise=True)
        fit.setToolTip("Fit the whole graph in the view")
        fit.clicked.connect(self.canvas.fit)
        legend = legend_label([("dot", style.ROLE["normal"], "camera"), ("dot", style.ROLE["collinear"], "in a collinear triplet"),
                               ("dot", style.ROLE["unregistered"], "not registered"),
                               ("line", style.edge_color(1.0), "pair (width: inliers)")])
        self.panel = ViewPanel("Viewing graph", self.canvas, legend, [self.layout_mode, fit])
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.panel)
        self.result = None
        self.nodes: dict[int, NodeItem] = {}
        self.edges: dict[int, EdgeItem] = {}
        self.positions = np.zeros((0, 2))
        self.canvas.item_clicked.connect(self._clicked)
        self.canvas.view_changed.connect(self._maybe_reorient)
        selection.changed.connect(self._update_highlight)
        self._orientation = None

    # ------------------------------------------------------------------
    def set_result(self, result) -> None:
        self.result = result
        has_pos = result is not None and any(m.n_registered for m in result.models)
        self.layout_mode.model().item(2).setEnabled(bool(has_pos))
        if result is not None:
            seq = result.options.frontend.pairing == "sequential" or result.inputs.kind != "images"
            self.layout_mode.blockSignals(True)
            if self.layout_mode.currentData() == "positions" and not has_pos or self._auto_mode:
                self.layout_mode.setCurrentIndex(0 if seq else 1)
            self.layout_mode.blockSignals(False)
        self._rebuild()

    def clear(self) -> None:
        self.set_result(None)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    def node_viewport_pos(self, i: int):
        return self.canvas.map_item_to_viewport(self.nodes[i])

    def edge_viewport_pos(self, p: int):
        return self.canvas.mapFromScene(self.edges[p].mid)

    def _mode_picked(self, _):
        self._auto_mode = False
        self._rebuild()

    def _vertical(self) -> bool:
        vp = self.canvas.viewport()
        return vp.height() > 1.15 * vp.width()

    # ------------------------------------------------------------------
    def _compute_layout(self, g) -> np.ndarray:
        n = g.n_images
        mode = self.layout_mode.currentData()
        if mode == "sequence":
            s = np.linspace(-0.5, 0.5, n) if n > 1 else np.zeros(n)
            return np.stack([np.zeros(n), s], 1) if self._vertical() else np.stack([s, np.zeros(n)], 1)
        if mode == "positions" and self.result is not None:
            pos = self._plan(self.result, n)
            if pos is not None:
                return pos
        init = layout.sequence_layout_cameras(n) * 2.0
        w = np.log1p(g.n_inliers) if len(g.pairs) else None
        return layout.spring_layout(n, g.pairs, w, iterations=250, init=init, seed=0)

    @staticmethod
    def _plan(result, n) -> np.ndarray | None:
        model_of = explain.model_index_of_cameras(result)
        if (model_of >= 0).sum() < 2:
            return None
        pos = np.zeros((n, 2))
        x0 = 0.0
        for k, m in enumerate(result.models):
            ids = np.flatnonzero(model_of == k)
            C = explain.centres(m)[ids]
            up = None
            if m.R is not None:
                up = -np.nanmean(np.asarray(m.R)[ids][:, 1, :], axis=0)
            p = layout.plan_positions(C, up) if len(ids) > 1 else np.zeros((len(ids), 2))
            p[:, 0] += x0 - (p[:, 0].min() if len(p) else 0)
            x0 = (p[:, 0].max() if len(p) else x0) + 0.3
            pos[ids] = p
        missing = np.flatnonzero(model_of < 0)
        pos = layout.normalise(pos)
        if len(missing):
            pos[missing] = np.stack([np.linspace(-0.5, 0.5, len(missing)), np.full(len(missing), 0.65)], 1)
        return pos

    def _rebuild(self):
        self.canvas.clear_scene()
        self.nodes, self.edges = {}, {}
        r = self.result
        if r is None:
            self.panel.set_subtitle("")
            return
        g = r.inputs.graph
        n = g.n_images
        self.positions = pos = self._compute_layout(g)
        roles = explain.camera_roles(r)
        res = explain.pair_residuals(r)
        inl = g.n_inliers.astype(float)
        if len(inl):
            lo, hi = np.log(max(inl.min(), 1)), np.log(max(inl.max(), 1))
            t = (np.log(np.maximum(inl, 1)) - lo) / max(hi - lo, 1e-9)
        else:
            t = inl
        sc = self.canvas.scene()
        mode = self.layout_mode.currentData()
        vertical = mode == "sequence" and self._vertical()
        self._orientation = vertical
        for p, (i, j) in enumerate(g.pairs):
            info = explain.pair_record(r, p, res)
            a, b = to_scene(pos[i]), to_scene(pos[j])
            chord = float(np.hypot(*(pos[j] - pos[i]))) * SCENE_SIZE
            # sequences: arcs on one side, higher for frames further apart; plans: a gentle bend, so edges
            # along a straight path do not hide each other
            bend = {"sequence": 0.42, "positions": 0.22}.get(mode, 0.0) * chord
            # (a positive bend is to the left of i -> j: above a left-to-right sequence, right of a downward one)
            e = EdgeItem(p, a, b, style.edge_color(t[p]), 1.0 + 4.0 * t[p],
                         alpha=150 + int(105 * t[p]), tooltip=pair_tooltip(info), bend=bend)
            sc.addItem(e)
            self.edges[p] = e
        degree = np.bincount(g.pairs.ravel(), minlength=n) if len(g.pairs) else np.zeros(n, int)
        reg = explain.registered(r)
        placed = explain.placements(r)
        labels = short_names(g.names)
        for i in range(n):
            role = roles[i]
            tip = (f"<b>{g.names[i]}</b><br>{len(g.keypoints[i]):,} keypoints, {degree[i]} verified pair{'' if degree[i] == 1 else 's'}<br>"
                   + {"collinear": "in a collinear triplet", "normal": "registered",
                      "unregistered": "not registered"}[role]
                   + {"points": ", placed from the model's points (P3P)",
                      "pair": ", anchored on a verified pair and the model's points"}.get(placed[i], "")
                   + "<br><i>click to select</i>")
            node = NodeItem(i, 9.0, style.ROLE[role], labels[i], tooltip=tip)
            node.place_label("left" if vertical else "below")
            node.setPos(to_scene(pos[i]))
            sc.addItem(node)
            self.nodes[i] = node
        self.panel.set_subtitle(f"{n} cameras · {len(g.pairs)} verified pairs · {int(reg.sum())} registered")
        self.canvas.fit()
        self._update_highlight()

    def _maybe_reorient(self):
        """A sequence runs along the longer side of the view: rebuild when a resize flips it."""
        if self.result is not None and self.layout_mode.currentData() == "sequence" \
                and self._orientation is not None and self._orientation != self._vertical():
            self._rebuild()

    def _update_highlight(self):
        if self.result is None:
            return
        sel = self.selection
        cams_related = set()
        if sel.triplet is not None and sel.triplet < len(self.result.cover.triplets):
            cams_related = set(map(int, self.result.cover.triplets[sel.triplet]))
        for i, node in self.nodes.items():
            node.set_state("selected" if sel.camera == i else "related" if i in cams_related else "")
        g = self.result.inputs.graph
        for p, e in self.edges.items():
            i, j = map(int, g.pairs[p])
            if sel.camera is not None and sel.camera in (i, j):
                e.set_state("incident")
            elif i in cams_related and j in cams_related:
                e.set_state("related")
            elif sel.camera is not None or cams_related:
                e.set_state("dim")
            else:
                e.set_state("")

    def _clicked(self, item):
        if isinstance(item, NodeItem):
            self.selection.select_camera(item.key, "graph")
        elif isinstance(item, EdgeItem):
            self.pair_clicked.emit(int(item.key))
        else:
            self.selection.clear()
