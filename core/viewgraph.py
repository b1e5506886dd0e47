"""The verified two-view geometry of an image collection: the viewing graph.

Every input (image folders, COLMAP databases, track files, synthetic scenes)
ends up as one `ViewGraph`. Later stages read nothing else about the images.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ViewGraph:
    """Images, their keypoints and the verified pairs between them.

    Conventions: `F[p]` relates pixel coordinates with x_i^T F x_j = 0 for
    `pairs[p] = (i, j)`, i < j. `E[p]`, when calibrated, does the same for
    normalised coordinates K^-1 x. `inliers[p]` holds keypoint indices
    (into `keypoints[i]` and `keypoints[j]`) of the matches that passed the
    two-view test.
    """

    names: list[str]
    sizes: np.ndarray  # (n, 2) width, height in pixels
    keypoints: list[np.ndarray]  # per image (k_i, 2) pixel coordinates
    pairs: np.ndarray  # (P, 2) int, i < j
    inliers: list[np.ndarray]  # per pair (k_p, 2) int keypoint indices
    F: np.ndarray  # (P, 3, 3)
    K: np.ndarray | None = None  # (n, 3, 3) when calibrated
    E: np.ndarray | None = None  # (P, 3, 3) when calibrated
    putative: list[np.ndarray] | None = None  # per pair, all matches before the two-view test
    colors: list[np.ndarray] | None = None  # per image (k_i, 3) uint8 keypoint colours
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        # keypoint indices as int32, half the memory of int64: the matches are most of a large input's
        # (1.3 GiB of the 2.0 GiB of a 2000-camera scene's graph and tracks)
        self.inliers = [np.asarray(m, np.int32).reshape(-1, 2) for m in self.inliers]
        if self.putative is not None:
            self.putative = [np.asarray(m, np.int32).reshape(-1, 2) for m in self.putative]

    @property
    def n_images(self) -> int:
        return len(self.names)

    @property
    def calibrated(self) -> bool:
        return self.K is not None and self.E is not None

    @property
    def n_inliers(self) -> np.ndarray:
        return np.array([len(m) for m in self.inliers], dtype=int)

    @property
    def principal_points(self) -> np.ndarray:
        """Each image's principal point: from K when known, else the image centre."""
        if self.K is not None:
            return self.K[:, :2, 2].copy()
        return self.sizes / 2.0

    def pair_index(self) -> dict[tuple[int, int], int]:
        return {(int(i), int(j)): p for p, (i, j) in enumerate(self.pairs)}

    def inlier_points(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (k, 2) in image i and image j of pair p's inliers."""
        i, j = self.pairs[p]
        m = self.inliers[p]
        return self.keypoints[i][m[:, 0]], self.keypoints[j][m[:, 1]]

    def tensors(self) -> np.ndarray:
        """The tensors that averaging works on: E when calibrated, else F."""
        return self.E if self.calibrated else self.F

    def subgraph(self, images: np.ndarray) -> "ViewGraph":
        """The graph restricted to `images` (sorted), renumbered from 0."""
        images = np.asarray(sorted(int(i) for i in images))
        remap = -np.ones(self.n_images, dtype=int)
        remap[images] = np.arange(len(images))
        keep = np.flatnonzero((remap[self.pairs[:, 0]] >= 0) & (remap[self.pairs[:, 1]] >= 0))

        def pick(seq):
            return None if seq is None else [seq[k] for k in keep]

        return ViewGraph(
            names=[self.names[i] for i in images],
            sizes=self.sizes[images],
            keypoints=[self.keypoints[i] for i in images],
            pairs=remap[self.pairs[keep]],
            inliers=pick(self.inliers),
            F=self.F[keep],
            K=None if self.K is None else self.K[images],
            E=None if self.E is None else self.E[keep],
            putative=pick(self.putative),
            colors=None if self.colors is None else [self.colors[i] for i in images],
            info=dict(self.info, parent_images=images.tolist()),
        )

    def track_colors(self, t) -> np.ndarray | None:
        """Each track's colour (n_tracks, 3) uint8: that of its first observation's keypoint."""
        if self.colors is None or t.n_tracks == 0:
            return None
        offsets = np.r_[0, np.cumsum([len(c) for c in self.colors])]
        first = np.r_[0, np.flatnonzero(np.diff(t.track)) + 1]
        return np.concatenate(self.colors)[offsets[t.image[first]] + t.keypoint[first]].astype(np.uint8)

    def adjacency(self):
        """The pairs as a sparse (n, n) matrix (one entry per pair, i < j), for scipy's graph routines."""
        from scipy.sparse import coo_matrix

        n = self.n_images
        return coo_matrix((np.ones(len(self.pairs)), (self.pairs[:, 0], self.pairs[:, 1])), shape=(n, n)).tocsr()

    def components(self, min_size: int = 1) -> list[np.ndarray]:
        """Connected components of the viewing graph, largest first."""
        from scipy.sparse.csgraph import connected_components

        _, labels = connected_components(self.adjacency(), directed=False)
        comps = [np.flatnonzero(labels == c) for c in np.unique(labels)]
        comps = [c for c in comps if len(c) >= min_size]
        return sorted(comps, key=len, reverse=True)


def pair_correspondences(graph: ViewGraph, pair_ids: np.ndarray, max_per_pair: int = 200,
                         seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inlier pixel correspondences of the listed pairs, concatenated.

    Returns owner (k,) index into pair_ids, xi (k, 2), xj (k, 2); at most
    max_per_pair per pair, evenly spread over the pair's inliers.
    """
    rng = np.random.default_rng(seed)
    owners, xis, xjs = [], [], []
    for q, p in enumerate(pair_ids):
        m = graph.inliers[p]
        if len(m) > max_per_pair:
            m = m[np.sort(rng.choice(len(m), max_per_pair, replace=False))]
        i, j = graph.pairs[p]
        owners.append(np.full(len(m), q))
        xis.append(graph.keypoints[i][m[:, 0]])
        xjs.append(graph.keypoints[j][m[:, 1]])
    if not owners:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(owners), np.concatenate(xis), np.concatenate(xjs)
