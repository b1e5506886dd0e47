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
