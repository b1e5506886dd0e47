"""The triplet cover highlights collinear triplets; clicking one opens an inspector on the right cameras.
Also: graph-edge hover and the match viewer.
"""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt

from app import style
from app_helpers import make_window, pixel_std, wait_until
from tests.helpers import synthetic_result

pytestmark = pytest.mark.gui


def _click(qtbot, canvas, pos):
    qtbot.mouseClick(canvas.viewport(), Qt.LeftButton, pos=pos)
    wait_until(lambda: False, 0.1)


def test_collinear_triplet_is_highlighted_and_opens_the_inspector(finished, qtbot, tmp_path):
    w = finished
    cv = w.cover_view
    c = w.result.cover
    col = np.flatnonzero(c.kept & c.collinear)
    assert len(col), "the KITTI subset should have kept collinear triplets"
    k = int(col[len(col) // 2])
    assert cv.nodes[k].base_color == style.ROLE["collinear"]
    dropped = np.flatnonzero(~c.kept)
    for d in dropped:  # dropped triplets are shown faded
        assert cv.nodes[int(d)].alpha < 255
    vmap = {int(a): v for v, a in enumerate(w.result.averaged.virtual.anchor)}
    assert set(cv.virtual_nodes) == set(vmap)  # every virtual camera has its diamond, tied to its triplet

    _click(qtbot, cv.canvas, cv.triplet_viewport_pos(k))
    insp = w.inspector
    assert insp is not None and wait_until(insp.isVisible, 3)
    assert w.selection.triplet == k
    names = [w.result.inputs.graph.names[i] for i in c.triplets[k]]
    assert insp.info.cameras == tuple(int(i) for i in c.triplets[k])
    assert [lab.text().split("</span> ")[-1] for lab in insp.camera_labels] == names
    assert insp.drawn["epipoles"] == 6 and insp.drawn["match"] == 3 and insp.drawn["lines"] >= 4
    text = insp.text.toPlainText()
    assert "COLLINEAR" in text and "below" in text
    if k in vmap:
        assert f"virtual camera v{vmap[k]}" in text
        # what the virtual cameras changed: the same run without them, computed on the inspector's thread
        assert wait_until(lambda: "px without" in insp.text.toPlainText(), 60), insp.text.toPlainText()
        assert "the three cameras moved by up to" in insp.text.toPlainText()
    assert insp.angle_gauge.threshold == pytest.approx(insp.info.angle_threshold_deg)
    assert insp.info.angle_deg < insp.info.angle_threshold_deg
    img = insp.grab().toImage()
    assert img.save(str(tmp_path / "inspector.png")) and pixel_std(img) > 4
    # the other views show the triplet's cameras
    for i in c.triplets[k]:
        assert w.graph_view.nodes[int(i)].state == "related"
    assert w.scene_view.builder.related == set(int(i) for i in c.triplets[k])
    # navigation: over the kept triplets only, and the main window follows (issue 18 item 7)
    insp.next_collinear.click()
    assert insp.info.index != k and insp.info.collinear
    assert w.selection.triplet == insp.info.index and w.selection.source == "inspector"
    kept = [int(j) for j in np.flatnonzero(c.kept)]
    j = kept.index(insp.info.index)
    if j + 1 < len(kept):
        insp.next_button.click()
        assert insp.info.index == kept[j + 1] and w.selection.triplet == kept[j + 1]
        insp.prev_button.click()
    assert insp.info.index == kept[j]
    while insp.prev_button.isEnabled():
        insp.prev_button.click()
    assert insp.info.index == kept[0]
    dropped = int(np.flatnonzero(~c.kept[:kept[-1]])[0])  # from a dropped triplet, Next goes to the next kept one
    insp.show_triplet(w.result, dropped)
    insp.next_button.click()
    assert insp.info.index == min(i for i in kept if i > dropped)
    insp.close()


def test_mixed_scene_colours_collinear_and_general_triplets_apart(themed_app):
    r = synthetic_result("mixed")
    w = make_window()
    try:
        w._show_result(r)
        c = r.cover
        colours = {w.cover_view.nodes[int(k)].base_color for k in np.flatnonzero(c.kept & c.collinear)}
        general = {w.cover_view.nodes[int(k)].base_color for k in np.flatnonzero(c.kept & ~c.collinear)}
        assert colours == {style.ROLE["collinear"]} and general == {style.ROLE["normal"]}
        # the inspector works without images (a track-file-like input): grey frames, same geometry
        k = int(np.flatnonzero(c.kept & ~c.collinear)[0])
        w.open_inspector(k)
        assert w.inspector.info.cameras == tuple(int(i) for i in c.triplets[k])
        assert "GENERAL POSITION" in w.inspector.text.toPlainText()
        w.inspector.close()
    finally:
        w.close()


def test_edge_hover_and_match_viewer(finished, qtbot):
    gv = finished.graph_view
    g = finished.result.inputs.graph
    target = None
    for p, e in gv.edges.items():  # an edge whose midpoint is not covered by a node or another edge
        pos = gv.edge_viewport_pos(p)
        if gv.canvas.itemAt(pos) is e:
            target = (p, pos)
            break
    assert target is not None
    p, pos = target
    tip = gv.edges[p].toolTip()
    assert "inliers" in tip and "tensor residual" in tip and g.names[g.pairs[p][0]] in tip
    qtbot.mouseMove(gv.canvas.viewport(), pos)
    assert wait_until(lambda: gv.edges[p]._hover, 2)
    _click(qtbot, gv.canvas, pos)
    mv = finished.match_viewer
    assert mv is not None and wait_until(mv.isVisible, 3)
    assert mv.pair == p
    assert mv.n_drawn["inliers"] > 0
    mv.show_inliers.setChecked(False)
    assert mv.n_drawn["inliers"] == 0
    mv.show_inliers.setChecked(True)
    mv.density.setValue(100)
    assert mv.n_drawn["inliers"] == len(g.inliers[p])
    assert pixel_std(mv.grab().toImage()) > 4
    mv.close()


def test_triplet_labels_show_at_the_default_zoom_without_overlapping(themed_app, qtbot):
    """Issue 18 item 10: triplet nodes were labelled only once every label of a row fitted, never at the
    default zoom. Now as many as fit are shown, none over another, and zooming in shows more."""
    r = synthetic_result("line", n=16, method="r4")
    w = make_window()
    try:
        w.resize(1600, 1000)
        w.show()
        w._show_result(r)
        qtbot.wait(100)
        view = w.cover_view
        canvas = view.canvas

        def shown():
            boxes = []
            for node in view.nodes.values():
                if node.label is not None and node.label.isVisible():
                    t = node.label.deviceTransform(canvas.viewportTransform())
                    boxes.append(t.mapRect(node.label.boundingRect()))
            return boxes

        boxes = shown()
        kept = int(r.cover.kept.sum())
        assert kept >= 12 and len(boxes) >= kept // 4, (len(boxes), kept)
        assert not any(a.intersects(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
        canvas.scale(4.0, 4.0)
        view._update_labels()
        assert len(shown()) > len(boxes)
    finally:
        w.close()
