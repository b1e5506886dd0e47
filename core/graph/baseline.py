"""Pairs without a baseline: pure rotation, or a camera that did not move (a parked car).

Such a pair's E or F is fitted to noise in its translation: averaging it
would scale the reconstruction by noise. Calibrated, a pair has a baseline
when the median parallax of its inliers (the angle between the rays once the
rotation is removed) exceeds a few times the angle of the inlier threshold.
Uncalibrated, a homography that explains (nearly) all of the pair's inliers
says the same (or that the scene is a plane, which leaves F undetermined
too).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..viewgraph import ViewGraph, pair_correspondences


def parallax_deg(graph: ViewGraph, max_per_pair: int = 200) -> np.ndarray:
    """Median inlier parallax of every pair of a calibrated graph, in degrees."""
    from ..poses import relative_poses

    owner, xi, xj = pair_correspondences(graph, np.arange(len(graph.pairs)), max_per_pair)
    Kinv = np.linalg.inv(graph.K)
    hi = np.einsum("kij,kj->ki", Kinv[graph.pairs[owner, 0]], np.c_[xi, np.ones(len(xi))])
    hj = np.einsum("kij,kj->ki", Kinv[graph.pairs[owner, 1]], np.c_[xj, np.ones(len(xj))])
    R, _, _ = relative_poses(graph.E, owner, hi, hj)
    ri = hi / np.linalg.norm(hi, axis=1, keepdims=True)
    rj = np.einsum("kab,kb->ka", R[owner], hj)
    rj /= np.linalg.norm(rj, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(ri * rj, axis=1), -1.0, 1.0)))
    out = np.full(len(graph.pairs), np.nan)
    order = np.lexsort((ang, owner))
    o, a = owner[order], ang[order]
    ids, start, count = np.unique(o, return_index=True, return_counts=True)
    out[ids] = 0.5 * (a[start + (count - 1) // 2] + a[start + count // 2])
    return out


def homography_share(graph: ViewGraph, threshold_px: float = 1.0, max_per_pair: int = 500) -> np.ndarray:
    """Per pair, the share of its inliers that one homography explains (uncalibrated test)."""
    out = np.full(len(graph.pairs), np.nan)
    rng = np.random.default_rng(0)
    for p in range(len(graph.pairs)):  # one small RANSAC per pair, as in the front end
        xi, xj = graph.inlier_points(p)
        if len(xi) > max_per_pair:
            sel = rng.choice(len(xi), max_per_pair, replace=False)
            xi, xj = xi[sel], xj[sel]
        if len(xi) < 8:
            continue
        cv2.setRNGSeed(p)
        H, mask = cv2.findHomography(xj.astype(np.float64), xi.astype(np.float64), cv2.USAC_MAGSAC, threshold_px)
        out[p] = 0.0 if mask is None else float(mask.mean())
    return out


def no_baseline_pairs(graph: ViewGraph, threshold_px: float = 1.0, factor: float = 3.0,
                      homography_limit: float = 0.95) -> tuple[np.ndarray, dict]:
    """Boolean mask of pairs without a baseline, and the measure behind it."""
    if graph.calibrated:
        par = parallax_deg(graph)
        f = 0.5 * (graph.K[:, 0, 0] + graph.K[:, 1, 1])
        limit = factor * np.degrees(threshold_px / np.minimum(f[graph.pairs[:, 0]], f[graph.pairs[:, 1]]))
        bad = par < limit
        return bad, {"measure": "median inlier parallax (deg)", "values": par, "limit": limit}
    share = homography_share(graph, 2.5 * threshold_px)  # transfer error: noise from both images
    return share >= homography_limit, {"measure": "share of inliers one homography explains", "values": share,
                                       "limit": homography_limit}


def drop_pairs(graph: ViewGraph, drop: np.ndarray) -> ViewGraph:
    """The graph without the flagged pairs (images stay)."""
    keep = ~drop
    pick = lambda seq: None if seq is None else [x for x, k in zip(seq, keep) if k]
    return ViewGraph(graph.names, graph.sizes, graph.keypoints, graph.pairs[keep], pick(graph.inliers), graph.F[keep],
                     K=graph.K, E=None if graph.E is None else graph.E[keep], putative=pick(graph.putative),
                     colors=graph.colors, info=dict(graph.info))
