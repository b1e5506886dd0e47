"""Small, connected, far-apart windows of a large viewing graph.

The metric upgrade of one long projective reconstruction does not hold: a
chain of hundreds of cameras drifts projectively, and no single plane at
infinity fits all of it (README, "Uncalibrated long sequences"). The
constraints that self-calibration uses are local, though: one shared focal
length, zero skew, square pixels. So a long uncalibrated input is
self-calibrated on a few windows, each small enough for the upgrade to hold,
spread over the graph so that a stretch of near-critical motion (a straight
road) does not decide alone.

A window is the `size` images nearest to a seed in hops of the viewing graph,
so it is connected and needs no image order: a video gives a stretch of
frames, a photo collection a neighbourhood. Among images as many hops away,
those with more pairs into the nearer ones come first (then the lower
index), which keeps a video's window one stretch. Seeds are picked
farthest-first: each is the image outside every earlier window that is as
many hops as possible from the earlier seeds.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import shortest_path

from ..viewgraph import ViewGraph


def _nearest(graph: ViewGraph, hops: np.ndarray, component: np.ndarray, size: int) -> np.ndarray:
    """The `size` images of `component` nearest in hops; ties: more pairs into nearer images first, then index."""
    i, j = graph.pairs.T
    inward = (np.bincount(j[hops[i] < hops[j]], minlength=graph.n_images)
              + np.bincount(i[hops[j] < hops[i]], minlength=graph.n_images))
    order = np.lexsort((component, -inward[component], hops[component]))
    return np.sort(component[order[:size]])


def calibration_windows(graph: ViewGraph, size: int, count: int) -> list[np.ndarray]:
    """Up to `count` windows of `size` images (sorted indices), from the graph's largest component.

    The first seed is the image farthest from the best-connected one (an end
    of a sequence); each further seed is the image outside the windows so far
    that is farthest from their seeds. Fewer windows when they cover the
    component before `count`.
    """
    component = graph.components()[0]
    if len(component) < size or count < 1:
        return []
    a = graph.adjacency()
    hops_from = lambda seed: shortest_path(a, directed=False, unweighted=True, indices=[seed])[0]  # noqa: E731
    degree = np.bincount(graph.pairs.ravel(), minlength=graph.n_images)
    centre = component[np.argmax(degree[component])]  # argmax: the lowest index among ties
    seed = component[np.argmax(hops_from(centre)[component])]
    nearest = np.full(graph.n_images, np.inf)
    windows, covered = [], np.zeros(graph.n_images, bool)
    while True:
        hops = hops_from(seed)
        windows.append(_nearest(graph, hops, component, size))
        covered[windows[-1]] = True
        nearest = np.minimum(nearest, hops)
        left = component[~covered[component]]
        if len(windows) == count or len(left) == 0:
            return windows
        seed = left[np.argmax(nearest[left])]
