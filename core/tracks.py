"""Point tracks: union-find over the pairwise inlier matches.

A track is one scene point seen in several images. A component that holds
two different keypoints of one image has a wrong match somewhere. A wrong
match that passed a pair's RANSAC chains two points' tracks together, and
chains of them grow into giant components: on a 300-frame KITTI trajectory
(10 % outlier matches; 0.2 % of the matches that RANSAC kept were wrong)
one component held 630,000 keypoints, and rejecting the inconsistent
components whole threw away 73 % of the matched keypoints. Inside such components, only matches
that close a triangle (both keypoints matched to a common third one) are
kept: a wrong match almost never does (2 of 13,657 did there, against 7,000
dropped right ones of 5.8 million). Components still inconsistent after
that are rejected whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components

from .viewgraph import ViewGraph


@dataclass
class Tracks:
    """Observations sorted by track: track id, image id, keypoint id and pixel position."""

    track: np.ndarray  # (N_obs,) int, 0..n_tracks-1
    image: np.ndarray  # (N_obs,) int
    keypoint: np.ndarray  # (N_obs,) int, index into the image's keypoints
    xy: np.ndarray  # (N_obs, 2) float pixels
    n_tracks: int

    @property
    def lengths(self) -> np.ndarray:
        return np.bincount(self.track, minlength=self.n_tracks)

    def observations(self, keep: np.ndarray) -> "Tracks":
        """Keep the observations flagged in the boolean mask `keep`; the tracks keep their numbers."""
        return Tracks(self.track[keep], self.image[keep], self.keypoint[keep], self.xy[keep], self.n_tracks)

    def select(self, keep_tracks: np.ndarray) -> "Tracks":
        """Keep the tracks flagged in the boolean mask `keep_tracks`, renumbered."""
        remap = -np.ones(self.n_tracks, dtype=int)
        remap[keep_tracks] = np.arange(int(np.count_nonzero(keep_tracks)))
        m = remap[self.track] >= 0
        return Tracks(remap[self.track[m]], self.image[m], self.keypoint[m], self.xy[m], int(np.count_nonzero(keep_tracks)))

    def restrict_images(self, images: np.ndarray, min_length: int = 2) -> "Tracks":
        """Drop observations outside `images` (a boolean mask over images), then short tracks."""
        t = self.observations(images[self.image])
        return t.select(t.lengths >= min_length)

    def thinned(self, max_views: int) -> "Tracks":
        """At most `max_views` observations per track, spread evenly along it (see `spread_views`)."""
        return self.observations(spread_views(self.track, max_views))


def spread_views(track: np.ndarray, max_views: int) -> np.ndarray:
    """Mask of at most `max_views` observations of each track: its first and last in the given order, and
    the rest evenly spaced between them.

    For solvers whose cost grows with the square of a track's length (a Schur complement couples
    every pair of cameras that see a point): the ends of a long track still tie its whole span. The
    spacing starts at a phase that differs from track to track, so that where many tracks see the same
    images, different tracks keep different ones and no image loses all its views.
    """
    track = np.asarray(track)
    if not len(track):
        return np.zeros(0, bool)
    order = np.argsort(track, kind="stable")
    L = np.bincount(track)
    start = np.r_[0, np.cumsum(L)[:-1]]
    r = np.empty(len(order), np.int64)
    r[order] = np.arange(len(order)) - start[track[order]]
    n = L[track].astype(np.int64) - 1  # the last rank
    a, b = max(int(max_views), 2) - 2, np.maximum(n - 1, 1)  # keep a of the b inner ranks 1 .. n - 1
    phase = (track.astype(np.int64) * 40503) % b  # a fixed, well-spread phase per track (Fibonacci hashing)
    inner = (r * a + phase) // b > ((r - 1) * a + phase) // b  # a steps of a Bresenham line over b ranks
    return (n <= a + 1) | (r == 0) | (r == n) | inner


def largest_view_cap(lengths: np.ndarray, within) -> int | None:
    """The largest cap K on views per track for which `within(min(lengths, K))` holds (at least 2);
    None when the tracks as they are already pass. `within` must hold less as K grows."""
    k = np.asarray(lengths, np.int64)
    k = k[k >= 2]
    if not len(k) or within(k):
        return None
    lo, hi = 2, int(k.max())  # within(lo) is taken as holding; within(hi) does not
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if within(np.minimum(k, mid)) else (lo, mid)
    return lo


def build_tracks(graph: ViewGraph, min_length: int = 2) -> Tracks:
    """Union-find (connected components) over every pair's inlier matches."""
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in graph.keypoints])])
    n_nodes = int(offsets[-1])
    if n_nodes == 0 or len(graph.pairs) == 0:
        return Tracks(*(np.zeros(0, dtype=int) for _ in range(3)), np.zeros((0, 2)), 0)
    a_parts, b_parts = [], []
    for (i, j), m in zip(graph.pairs, graph.inliers):
        if len(m):
            a_parts.append(offsets[i] + m[:, 0])
            b_parts.append(offsets[j] + m[:, 1])
    if not a_parts:
        return Tracks(*(np.zeros(0, dtype=int) for _ in range(3)), np.zeros((0, 2)), 0)
    a, b = np.concatenate(a_parts), np.concatenate(b_parts)
    nodes, image, label, consistent = _components(a, b, offsets, graph.n_images)
    inside = ~consistent[label[a]]
    if inside.any():  # of the inconsistent components, keep the matches that close a triangle
        keep = ~inside
        keep[np.flatnonzero(inside)[_closes_triangle(a[inside], b[inside], n_nodes)]] = True
        a, b = a[keep], b[keep]
        nodes, image, label, consistent = _components(a, b, offsets, graph.n_images)
    comp = label[nodes]
    size = np.bincount(comp, minlength=len(consistent))
    good = consistent & (size >= min_length)
    m = good[comp]
    nodes, image, comp = nodes[m], image[m], comp[m]
    ids, track = np.unique(comp, return_inverse=True)
    order = np.lexsort((image, track))
    nodes, image, track = nodes[order], image[order], track[order]
    keypoint = nodes - offsets[image]
    xy = np.concatenate(graph.keypoints)[nodes] if n_nodes else np.zeros((0, 2))
    return Tracks(track, image, keypoint, xy, len(ids))


def _components(a: np.ndarray, b: np.ndarray, offsets: np.ndarray, n_images: int):
    """The keypoint nodes that the matches (a, b) use, their images, every node's component label, and
    which components hold no image twice."""
    n_nodes = int(offsets[-1])
    used = np.zeros(n_nodes, dtype=bool)
    used[a] = True
    used[b] = True
    nodes = np.flatnonzero(used)
    image = np.searchsorted(offsets, nodes, side="right") - 1
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n_nodes, n_nodes)), directed=False)
    comp = label[nodes]
    images_in = np.bincount(np.unique(comp.astype(np.int64) * n_images + image) // n_images, minlength=label.max() + 1)
    return nodes, image, label, images_in == np.bincount(comp, minlength=label.max() + 1)


def _closes_triangle(a: np.ndarray, b: np.ndarray, n_nodes: int, chunk: int = 500_000) -> np.ndarray:
    """Whether each match (a, b) closes a triangle: a and b both matched to some third keypoint.

    Row-wise products of the sparse adjacency, a chunk of matches at a time (a keypoint has a
    handful of matches, so each chunk costs its matches times that handful).
    """
    A = csr_matrix((np.ones(2 * len(a), np.int32), (np.r_[a, b], np.r_[b, a])), shape=(n_nodes, n_nodes))
    out = np.zeros(len(a), bool)
    for s in range(0, len(a), chunk):  # a loop over chunks, for memory
        u, v = a[s:s + chunk], b[s:s + chunk]
        out[s:s + chunk] = np.asarray(A[u].multiply(A[v]).sum(axis=1)).ravel() > 0
    return out


CANDIDATES = 2 ** 22  # candidate observations per pass of triplet_correspondences


def triplet_correspondences(tracks: Tracks, triplets: np.ndarray, max_per_triplet: int = 300,
                            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """3-view correspondences of each triplet: tracks seen in all three of its images.

    Returns owner (k,) triplet index and obs (k, 3) observation indices (into
    the track arrays) for images (a, b, c) of each sorted triplet. At most
    `max_per_triplet` tracks per triplet, picked at random (seeded). Uses a
    sorted (image, track) key index, so no dense visibility matrix is built.
    """
    t = np.sort(np.asarray(triplets, int), axis=1)
    T = max(tracks.n_tracks, 1)
    key = tracks.image.astype(np.int64) * T + tracks.track
    order = np.argsort(key)
    skey = key[order]
    # candidate tracks of a triplet: the tracks of its first image
    first_obs_by_image = np.searchsorted(skey, np.arange(t.max() + 2 if len(t) else 1, dtype=np.int64) * T)
    starts = first_obs_by_image[t[:, 0]]
    ends = first_obs_by_image[t[:, 0] + 1]
    # a triplet with an image that has no observations (a virtual camera's) has no candidates: on
    # Golden Statue's 733 triplets, 537 of them virtual, they were 88 % of the lookups
    seen = np.diff(first_obs_by_image) > 0
    counts = np.where(seen[t].all(axis=1), ends - starts, 0)
    rng = np.random.default_rng(seed)

    def matches(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Those of triplets lo to hi: the tracks of each one's first image, looked up in its other two."""
        n = counts[lo:hi]
        owner = np.repeat(np.arange(lo, hi), n)
        pos = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + np.repeat(starts[lo:hi], n)
        obs_a = order[pos]
        trk = tracks.track[obs_a]

        def lookup(img):
            k = img.astype(np.int64) * T + trk
            p = np.minimum(np.searchsorted(skey, k), len(skey) - 1)
            return np.where(skey[p] == k, order[p], -1)

        obs_b = lookup(t[owner, 1])
        obs_c = lookup(t[owner, 2])
        ok = (obs_b >= 0) & (obs_c >= 0)
        owner, obs = owner[ok], np.stack([obs_a[ok], obs_b[ok], obs_c[ok]], axis=1)
        if max_per_triplet and len(owner):
            r = rng.random(len(owner))
            # owner is sorted and r < 1, so one sort of owner + r orders each triplet's matches by r (4.6 times
            # faster than lexsort on Golden Statue's 3.7 million)
            o = np.argsort(owner + r, kind="stable")
            owner, obs = owner[o], obs[o]
            size = np.bincount(owner - lo, minlength=hi - lo)
            keep = np.arange(len(owner)) - np.repeat(np.cumsum(size) - size, size) < max_per_triplet
            owner, obs = owner[keep], obs[keep]
        return owner, obs

    # triplets a bounded number of candidates at a time (each has its first image's observations: millions
    # on a long trajectory); the random draws follow one stream, so the result is that of one pass
    cuts = np.unique(np.r_[0, np.searchsorted(np.cumsum(counts), np.arange(CANDIDATES, int(counts.sum()), CANDIDATES),
                                              side="right"), len(t)])
    parts = [matches(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:])]
    if not parts:
        return np.zeros(0, int), np.zeros((0, 3), int)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


MIN_SHARED_POINTS = 5  # the points a calibrated relative pose needs: fewer leave two cameras' frames untied


def tied_groups(tracks: Tracks, n_images: int, min_shared: int = MIN_SHARED_POINTS) -> np.ndarray:
    """Label (n_images,) of the groups of images that shared points tie together; -1 for an image without any.

    Two images are tied when they see `min_shared` or more points in common,
    and a group is a connected set of ties. Bundle adjustment and the centre
    re-solve see cameras only through their points, so between two groups
    they have nothing that fixes the relative position and scale: one model
    over both is not determined (its normal equations are singular).
    """
    counts = tracks.lengths[tracks.track]
    seen = counts >= 2
    A = coo_matrix((np.ones(int(seen.sum())), (tracks.image[seen], tracks.track[seen])),
                   shape=(n_images, max(tracks.n_tracks, 1))).tocsr()
    shared = (A @ A.T).tocoo()
    keep = (shared.data >= min_shared) & (shared.row != shared.col)
    ties = coo_matrix((np.ones(int(keep.sum())), (shared.row[keep], shared.col[keep])), shape=(n_images, n_images))
    _, label = connected_components(ties, directed=False)
    alone = np.bincount(label, minlength=n_images)[label] == 1
    return np.where(alone, -1, label)
