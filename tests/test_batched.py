"""Batches split over threads give bitwise the answer of one call."""

import numpy as np
import pytest

from core import batched
from core.averaging.admm import average
from core.averaging.projections import PROJECTIONS
from core.graph.cover import triangles
from core.nview import PairBlocks, hartley_normalisers, normalise_blocks
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


@pytest.fixture
def two_threads():
    before = batched.threads()
    batched.set_threads(2)
    yield
    batched.set_threads(before)


def test_a_split_batch_is_bitwise_the_whole(two_threads, rng):
    Z = rng.normal(size=(3 * batched.MIN_CHUNK + 7, 9, 9))
    for name, project in PROJECTIONS.items():
        assert np.array_equal(batched.split_map(project, Z), project(Z)), name
    small = Z[:batched.MIN_CHUNK]  # too small to split: one call, on the caller's thread
    assert np.array_equal(batched.split_map(PROJECTIONS["rank6"], small), PROJECTIONS["rank6"](small))


def test_the_averaging_is_bitwise_the_same_on_one_thread_and_on_two():
    scene = make_scene(SceneOptions(layout="random", n_cameras=14, n_points=1000, seed=0))
    g = measure(scene, MeasureOptions(noise_px=1.0, calibrated=False, seed=0))
    B = normalise_blocks(PairBlocks(g.n_images, g.pairs, g.F), hartley_normalisers(g.keypoints, g.sizes))
    tri = triangles(g.pairs, g.n_images)
    assert len(tri) > 2 * batched.MIN_CHUNK
    before = batched.threads()
    try:
        batched.set_threads(1)
        one = average(B, tri, "gpsfm")
        batched.set_threads(2)
        two = average(B, tri, "gpsfm")
    finally:
        batched.set_threads(before)
    assert one.iterations == two.iterations and np.array_equal(one.Y.blocks, two.Y.blocks)


def test_the_triangulations_are_bitwise_the_same_on_one_thread_and_on_two():
    from core.projective import triangulate_two
    from core.recovery.triangulate import triangulate
    from core.tracks import build_tracks

    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=1500, seed=0))
    g = measure(scene, MeasureOptions(noise_px=0.5, calibrated=True, seed=0))
    tracks = build_tracks(g)
    assert tracks.n_tracks > 2 * batched.MIN_CHUNK
    first = np.flatnonzero(tracks.image == 0)
    second = np.flatnonzero(tracks.image == 1)
    common, a, b = np.intersect1d(tracks.track[first], tracks.track[second], return_indices=True)
    x1 = np.c_[tracks.xy[first[a]], np.ones(len(a))]
    x2 = np.c_[tracks.xy[second[b]], np.ones(len(b))]
    P1, P2 = np.repeat(scene.P[:1], len(a), 0), np.repeat(scene.P[1:2], len(b), 0)
    assert len(common) > 2 * batched.MIN_CHUNK
    before = batched.threads()
    try:
        out = []
        for t in (1, 2):
            batched.set_threads(t)
            out.append((triangulate(scene.P, tracks)[0], triangulate_two(P1, P2, x1, x2)))
    finally:
        batched.set_threads(before)
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
