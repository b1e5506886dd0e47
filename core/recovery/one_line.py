"""Whether the whole set of cameras lies on one line, and not only each of its triplets.

Every triplet of a gently curving trajectory, an arc or a ring can be
collinear within its tolerance while the set is far from one line: on a
300-frame KITTI window whose road turns, every candidate triplet passed
the triplet test, and R4, whose rank-4 blocks assume one line for the
whole chain, registered 168 of 300 cameras, 43 m off (VC: all, 0.10 m).
What a triplet test cannot see is the sum of small turns, so here every
verified pair's baseline is put into one world frame: each pair's rotation
and translation direction come from its own tensor (cheirality on its
inliers), the rotations are averaged over all pairs, and the baselines'
world directions R_i^T t_ij are compared with their principal axis. On
one line they are all parallel, whatever the spacing of the cameras.

Without a calibration the pairs' tensors are read through the same stand-in
intrinsics as the triplet test's angle (focal = the long side). The
directions are then approximate: a stand-in focal length longer than the
true one (the usual case) makes the angles smaller, so the test errs
towards one line. The turns of `linea benchmark auto --uncalibrated` still
measured 21 to 23 degrees against the threshold's 9.9 (36 to 41 calibrated).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, shortest_path

from ..geometry import normalised_points, unit_frobenius
from ..graph.collinearity import pseudo_intrinsics
from ..viewgraph import ViewGraph, pair_correspondences
from ..poses import relative_poses
from .rotations import average_rotations
from .stitch import group_median


def _chained_rotations(n: int, a: np.ndarray, b: np.ndarray, M: np.ndarray, root: int) -> np.ndarray:
    """Rotations composed along a breadth-first tree of the pairs (R_a = M R_b), a start for averaging.

    One batch per level of the tree; cameras the tree does not reach keep the identity.
    """
    edge = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    _, parent = breadth_first_order(edge, root, directed=False)
    level = shortest_path(edge, unweighted=True, directed=False, indices=root)
    child = np.flatnonzero((parent >= 0) & np.isfinite(level))
    p = parent[child]
    keys = a.astype(np.int64) * n + b
    order = np.argsort(keys)
    down, up = p.astype(np.int64) * n + child, child.astype(np.int64) * n + p
    forward = np.isin(down, keys)  # the pair is (parent, child): R_child = M^T R_parent; else R_child = M R_parent
    k = order[np.searchsorted(keys[order], np.where(forward, down, up))]
    step = np.where(forward[:, None, None], np.swapaxes(M[k], 1, 2), M[k])
    R = np.repeat(np.eye(3)[None], n, axis=0)
    for depth in range(1, int(level[child].max()) + 1 if len(child) else 1):  # a loop over levels, not cameras
        at = level[child] == depth
        R[child[at]] = step[at] @ R[p[at]]
    return R


def baseline_spread_deg(graph: ViewGraph, min_inliers: int, seed: int = 0) -> float:
    """How far (degrees) the most turned camera's baselines are from the set's one line.

    Each camera is judged by the median angle of its pairs' baselines from
    their common axis (a wrong pair among them does not count), and the set
    by its worst camera: a turn of a few frames at the end of a long straight
    road is enough to break one line. Over the largest set of images that
    the pairs with `min_inliers` or more inliers connect; 0 when fewer than
    two such pairs exist.
    """
    strong = np.flatnonzero(graph.n_inliers >= min_inliers)
    n = graph.n_images
    if len(strong) < 2:
        return 0.0
    pairs = graph.pairs[strong]
    _, label = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                    directed=False)
    main = np.argmax(np.bincount(label[pairs[:, 0]], minlength=label.max() + 1))
    inside = label[pairs[:, 0]] == main
    strong, pairs = strong[inside], pairs[inside]
    K = graph.K if graph.K is not None else pseudo_intrinsics(graph.sizes, graph.principal_points)
    Kinv = np.linalg.inv(K)
    i, j = pairs[:, 0], pairs[:, 1]
    E = graph.E[strong] if graph.calibrated else np.swapaxes(K[i], 1, 2) @ graph.F[strong] @ K[j]
    owner, xi, xj = pair_correspondences(graph, strong, 50, seed)
    R_ij, t_ij, _ = relative_poses(unit_frobenius(E), owner, normalised_points(Kinv, i[owner], xi),
                                   normalised_points(Kinv, j[owner], xj))
    start = _chained_rotations(n, i, j, R_ij, root=int(i[0]))
    R, _ = average_rotations(start, i, j, R_ij, fixed=int(i[0]))
    d = np.einsum("kji,kj->ki", R[i], t_ij)  # R_i^T t_ij: camera i's centre seen from j, in the world frame
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    axis = np.linalg.eigh(d.T @ d)[1][:, -1]
    angle = np.degrees(np.arccos(np.clip(np.abs(d @ axis), 0.0, 1.0)))
    cameras = np.r_[i, j]
    per_camera = group_median(cameras, np.r_[angle, angle][:, None], np.unique(cameras))[:, 0]
    return float(per_camera.max())
