"""Tracks from pairwise matches: a wrong match that chains two points' tracks costs only itself."""

from dataclasses import replace

import numpy as np

from core.tracks import Tracks, build_tracks
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _graph():
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=6, n_points=300, seed=3))
    return scene, measure(scene, MeasureOptions(exact=True, seed=3))


def _as_sets(t):
    """Each track as the set of its (image, keypoint) observations."""
    return {frozenset(zip(t.image[t.track == k].tolist(), t.keypoint[t.track == k].tolist())) for k in range(t.n_tracks)}


def _wrong_matches(graph, how_many: int, rng):
    """Inlier lists with `how_many` extra matches, each between keypoints of two different tracks seen in both images."""
    inliers = [m.copy() for m in graph.inliers]
    for p in rng.choice(len(graph.pairs), size=how_many, replace=False):
        m = inliers[p]
        r = rng.choice(len(m), size=2, replace=False)
        inliers[p] = np.vstack([m, [[m[r[0], 0], m[r[1], 1]]]])  # keypoint of one point to that of another
    return replace(graph, inliers=inliers)


def test_clean_matches_give_one_track_per_point():
    scene, graph = _graph()
    t = build_tracks(graph)
    idx = [scene.project_visible(c)[0] for c in range(scene.n_cameras)]
    point = np.array([idx[i][k] for i, k in zip(t.image, t.keypoint)])
    assert t.n_tracks > 200
    for k in range(t.n_tracks):  # every track is one point, and no point has two tracks
        assert len(np.unique(point[t.track == k])) == 1
    assert len(np.unique(point)) == t.n_tracks


def test_wrong_matches_that_chain_tracks_are_dropped_and_the_tracks_kept():
    _, graph = _graph()
    clean = _as_sets(build_tracks(graph))
    for seed in range(3):
        corrupted = _wrong_matches(graph, 5, np.random.default_rng(seed))
        t = build_tracks(corrupted)
        # each wrong match puts two keypoints of one image into one component: rejecting those components
        # whole would lose every track they chain; without a closed triangle the wrong match alone goes
        assert _as_sets(t) == clean


def test_wrong_matches_that_close_a_triangle_still_reject_their_component():
    _, graph = _graph()
    t0 = build_tracks(graph)
    kp = {(int(i), int(tr)): int(k) for i, tr, k in zip(t0.image, t0.track, t0.keypoint)}
    in_012 = [tr for tr in range(t0.n_tracks) if all((i, tr) in kp for i in (0, 1, 2))]
    A, C = in_012[0], in_012[1]
    pairs = [tuple(p) for p in graph.pairs.tolist()]
    inliers = [m.copy() for m in graph.inliers]
    # A's keypoints in images 0 and 1 both matched to C's in image 2: each wrong match closes a triangle
    # through the other, and the component they make holds two keypoints of image 2
    for i, p in ((0, pairs.index((0, 2))), (1, pairs.index((1, 2)))):
        inliers[p] = np.vstack([inliers[p], [[kp[(i, A)], kp[(2, C)]]]])
    t = build_tracks(replace(graph, inliers=inliers))
    kept = _as_sets(t)
    assert kept == _as_sets(t0) - {s for s in _as_sets(t0) if (0, kp[(0, A)]) in s or (2, kp[(2, C)]) in s}


def test_thinned_tracks_keep_their_ends_and_spread_the_rest_evenly():
    lengths = np.array([3, 10, 11, 71])
    track = np.repeat(np.arange(4), lengths)
    image = np.concatenate([np.arange(n) for n in lengths])
    t = Tracks(track, image, image, np.zeros((len(image), 2)), 4).thinned(10)
    assert t.lengths.tolist() == [3, 10, 10, 10]
    long = t.image[t.track == 3]
    assert long[0] == 0 and long[-1] == 70 and np.ptp(np.diff(long)) <= 1  # ends kept, even steps
    assert np.array_equal(t.image[t.track == 1], np.arange(10))  # short enough: untouched
