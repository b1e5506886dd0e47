"""Selecting a camera anywhere selects it everywhere: graph click, 3D pick, cover click, inspector."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from app_helpers import wait_until

pytestmark = pytest.mark.gui


def _cover_states(w, cam):
    """Kept triplets: (contains the camera, state); dropped ones are left out (they stay faded)."""
    c = w.result.cover
    return {k: (cam in c.triplets[k], node.state) for k, node in w.cover_view.nodes.items() if c.kept[k]}


def test_click_in_graph_selects_in_all_views(finished, qtbot):
    w = finished
    gv = w.graph_view
    qtbot.mouseClick(gv.canvas.viewport(), Qt.LeftButton, pos=gv.node_viewport_pos(3))
    wait_until(lambda: False, 0.1)
    assert w.selection.camera == 3 and w.selection.source == "graph"
    assert gv.nodes[3].state == "selected"
    assert all(n.state != "selected" for i, n in gv.nodes.items() if i != 3)
    assert w.scene_view.builder.selected == 3 and "sel" in w.scene_view.builder.actors
    for k, (contains, state) in _cover_states(w, 3).items():
        assert state == ("marked" if contains else "dim"), k
    assert "000003" in w.stage_label.text()


def test_pick_in_3d_selects_in_the_other_views(finished, qtbot):
    w = finished
    sv = w.scene_view
    sv.reset_view()
    wait_until(lambda: False, 0.2)
    x, y = sv.camera_display_pos(4)
    widget = sv.plotter.interactor
    assert 0 <= x < widget.width() and 0 <= y < widget.height()
    # a real click on the VTK widget: Qt press/release -> VTK events -> our pick
    qtbot.mouseClick(widget, Qt.LeftButton, pos=QPoint(int(round(x)), int(round(y))))
    assert wait_until(lambda: w.selection.camera is not None, 2)
    picked = w.selection.camera
    # frusta of neighbouring frames overlap on screen: the pick is the nearest centre, 4 or a neighbour
    assert abs(picked - 4) <= 1 and w.selection.source == "scene"
    assert sv.pick(x, y) == ("camera", 4)  # exactly at the projected centre: camera 4
    assert w.graph_view.nodes[4].state == "selected"
    assert all(state == ("marked" if contains else "dim") for contains, state in _cover_states(w, 4).values())


def test_click_in_cover_selects_the_triplet_cameras(finished, qtbot):
    w = finished
    cv = w.cover_view
    k = next(iter(cv.nodes))
    qtbot.mouseClick(cv.canvas.viewport(), Qt.LeftButton, pos=cv.triplet_viewport_pos(k))
    assert wait_until(lambda: w.selection.triplet == k, 2)
    cams = set(int(i) for i in w.result.cover.triplets[k])
    assert {i for i, n in w.graph_view.nodes.items() if n.state == "related"} == cams
    assert w.scene_view.builder.related == cams
    assert cv.nodes[k].state == "selected"
    if w.inspector is not None:
        # the inspector's camera chips select a camera back in the views
        w.inspector.camera_labels[1].mousePressEvent(None)
        assert w.selection.camera == w.inspector.info.cameras[1]
        assert w.graph_view.nodes[w.selection.camera].state == "selected"
        w.inspector.close()


def test_clicking_empty_space_clears_and_selection_does_not_loop(finished, qtbot):
    w = finished
    w.selection.select_camera(2)
    n = []
    w.selection.changed.connect(lambda: n.append(1))
    w.selection.select_camera(2)  # same value: no signal
    assert n == []
    gv = w.graph_view
    qtbot.mouseClick(gv.canvas.viewport(), Qt.LeftButton, pos=QPoint(3, 3))
    assert w.selection.camera is None and n == [1]
    assert all(node.state == "" for node in gv.nodes.values())


@pytest.mark.parametrize("size", [(1600, 1000), (1280, 800), (900, 1000)])
def test_reset_view_frames_every_camera_and_virtual_camera(finished, size):
    """Issue 18 item 3: after Reset view every camera and virtual camera lies inside the 3D view, which it fills."""
    w = finished
    old = w.size()
    w.resize(*size)
    wait_until(lambda: False, 0.3)
    sv = w.scene_view
    sv.reset_view()
    widget = sv.plotter.interactor
    width, height = widget.width(), widget.height()
    ids, xy, vnodes, vxy = sv.builder.display_positions(width, height)
    assert len(ids) == sv.n_cameras > 0 and len(vnodes) > 0  # the sample run builds virtual cameras
    every = np.vstack([xy, vxy])
    assert np.isfinite(every).all()
    assert (every[:, 0] >= 0).all() and (every[:, 0] <= width).all(), (every[:, 0].min(), every[:, 0].max(), width)
    assert (every[:, 1] >= 0).all() and (every[:, 1] <= height).all(), (every[:, 1].min(), every[:, 1].max(), height)
    span = every.max(axis=0) - every.min(axis=0)
    assert span[0] > 0.5 * width or span[1] > 0.5 * height  # framed, not lost in the distance
    w.resize(old)
    wait_until(lambda: False, 0.3)
    sv.reset_view()
