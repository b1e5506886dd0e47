"""Tracks from pairwise matches: a wrong match that chains two points' tracks costs only itself."""

import itertools
from dataclasses import replace

import numpy as np

from core.tracks import Tracks, build_tracks, triplet_correspondences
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
    assert long[0] == 0 and long[-1] == 70  # ends kept
    assert np.ptp(np.diff(long[1:-1])) <= 1 and np.diff(long).max() <= 2 * 69 / 8  # even steps between them
    assert np.array_equal(t.image[t.track == 1], np.arange(10))  # short enough: untouched


def test_tracks_that_see_the_same_images_keep_different_ones():
    """Thinned, many tracks through the same images still leave every image about as many views."""
    track, image = np.repeat(np.arange(600), 12), np.tile(np.arange(12), 600)
    t = Tracks(track, image, image, np.zeros((len(image), 2)), 600).thinned(5)
    per_image = np.bincount(t.image, minlength=12)
    assert (t.lengths == 5).all() and per_image[0] == per_image[11] == 600
    assert np.ptp(per_image[1:11]) <= 0.1 * per_image[1:11].mean()


def _random_tracks(rng, n_images=6, n_tracks=400):
    """Tracks seen in random subsets of the images (2 or more each)."""
    track, image = [], []
    for k in range(n_tracks):
        views = np.sort(rng.choice(n_images, size=rng.integers(2, n_images + 1), replace=False))
        track += [k] * len(views)
        image += views.tolist()
    track, image = np.array(track), np.array(image)
    return Tracks(track, image, np.arange(len(track)), rng.random((len(track), 2)), n_tracks)


def test_triplet_correspondences_are_the_tracks_seen_in_all_three_images():
    rng = np.random.default_rng(3)
    t = _random_tracks(rng)
    triplets = np.array([[0, 1, 2], [5, 3, 1], [2, 4, 5], [0, 4, 9]])  # image 9 has no observation (a virtual camera)
    owner, obs = triplet_correspondences(t, triplets, max_per_triplet=0)
    seen = np.zeros((t.n_tracks, 10), bool)
    seen[t.track, t.image] = True
    for k, tri in enumerate(np.sort(triplets, axis=1)):
        mine = obs[owner == k]
        expected = np.flatnonzero(seen[:, tri].all(axis=1))
        assert sorted(t.track[mine[:, 0]]) == expected.tolist()
        assert np.all(t.image[mine] == tri) and np.all(t.track[mine] == t.track[mine[:, :1]])
    assert not np.any(owner == 3)


def test_triplet_correspondences_keep_a_seeded_random_subset_of_each_triplet():
    rng = np.random.default_rng(4)
    t = _random_tracks(rng)
    triplets = np.array([[0, 1, 2], [3, 4, 5], [1, 2, 3]])
    all_owner, all_obs = triplet_correspondences(t, triplets, max_per_triplet=0)
    owner, obs = triplet_correspondences(t, triplets, max_per_triplet=20, seed=7)
    again = triplet_correspondences(t, triplets, max_per_triplet=20, seed=7)
    other = triplet_correspondences(t, triplets, max_per_triplet=20, seed=8)
    assert np.array_equal(owner, again[0]) and np.array_equal(obs, again[1])
    assert not np.array_equal(obs, other[1])
    for k in range(len(triplets)):
        total = int(np.sum(all_owner == k))
        mine = obs[owner == k]
        assert len(mine) == min(20, total) and total > 20
        assert {tuple(r) for r in mine} <= {tuple(r) for r in all_obs[all_owner == k]}
        assert len({tuple(r) for r in mine}) == len(mine)
    # the picks are spread over the triplet's matches, not the first 20 of them
    assert np.max(t.track[obs[owner == 0][:, 0]]) > np.sort(t.track[all_obs[all_owner == 0][:, 0]])[19]


def test_triplet_correspondences_in_bounded_passes_are_those_of_one_pass(monkeypatch):
    """Many triplets, a few candidates per pass: the same matches and the same random picks."""
    import core.tracks as tracks_module

    rng = np.random.default_rng(5)
    t = _random_tracks(rng, n_images=8)
    triplets = np.array(list(itertools.combinations(range(8), 3)))
    for cap in (0, 25):
        whole = triplet_correspondences(t, triplets, max_per_triplet=cap, seed=3)
        monkeypatch.setattr(tracks_module, "CANDIDATES", 500)
        parts = triplet_correspondences(t, triplets, max_per_triplet=cap, seed=3)
        monkeypatch.undo()
        assert len(whole[0]) > 1000
        np.testing.assert_array_equal(parts[0], whole[0])
        np.testing.assert_array_equal(parts[1], whole[1])
