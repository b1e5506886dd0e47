"""Calibration windows: connected, of the asked size, spread over the graph, the same every time."""

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.graph.windows import calibration_windows
from core.viewgraph import ViewGraph


def graph_of(n: int, pairs) -> ViewGraph:
    pairs = np.array(sorted({(min(i, j), max(i, j)) for i, j in pairs}), int)
    return ViewGraph([f"{i:04d}" for i in range(n)], np.full((n, 2), 100.0), [np.zeros((0, 2))] * n, pairs,
                     [np.zeros((0, 2), int)] * len(pairs), np.zeros((len(pairs), 3, 3)))


def sequence(n: int, reach: int = 3, order=None) -> ViewGraph:
    """Frames of a video, each matched to the next `reach`; `order` shuffles the image numbering."""
    order = np.arange(n) if order is None else order
    return graph_of(n, [(order[i], order[j]) for i in range(n) for j in range(i + 1, min(n, i + reach + 1))])


def connected(g: ViewGraph, images) -> bool:
    a = coo_matrix((np.ones(len(g.pairs)), tuple(g.pairs.T)), shape=(g.n_images,) * 2).tocsr()[images][:, images]
    return connected_components(a, directed=False)[0] == 1


def test_windows_of_a_sequence_are_stretches_from_its_ends_inwards():
    g = sequence(300)
    w = calibration_windows(g, 40, 5)
    assert [len(x) for x in w] == [40] * 5
    assert all(np.array_equal(x, np.arange(x[0], x[0] + 40)) for x in w)  # a stretch of frames
    starts = sorted(x[0] for x in w)
    assert starts[0] == 0 and starts[-1] == 260  # both ends, then inwards
    assert min(np.diff(starts)) >= 40  # no two overlap on a sequence this long


def test_windows_need_no_image_order_and_stay_connected():
    rng = np.random.default_rng(0)
    order = rng.permutation(300)
    g = sequence(300, order=order)
    position = np.argsort(order)  # where along the sequence each image is
    for x in calibration_windows(g, 40, 5):
        assert connected(g, x)
        p = np.sort(position[x])
        assert p[-1] - p[0] == 39  # still one stretch of the sequence


def test_windows_come_from_the_largest_component_and_are_deterministic():
    g = graph_of(130, [(i, i + 1) for i in range(99)] + [(i, i + 1) for i in range(100, 129)])
    w = calibration_windows(g, 20, 3)
    assert all(x.max() < 100 for x in w)
    assert all(np.array_equal(a, b) for a, b in zip(w, calibration_windows(g, 20, 3)))
    assert calibration_windows(graph_of(10, [(i, i + 1) for i in range(9)]), 20, 3) == []


def test_a_small_component_gives_as_many_windows_as_it_has_room_for_and_no_more():
    g = sequence(50)
    w = calibration_windows(g, 50, 4)
    assert len(w) == 1 and np.array_equal(w[0], np.arange(50))  # every image is in the one window: the seeds stop
