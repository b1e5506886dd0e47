"""Images that no stitched triplet placed, registered from the model's own points (absolute pose).

A triplet method places an image only where it sits in a triplet of
verified pairs, joined to the rest through shared pairs. Real collections
leave images outside that: an image matched to a single other one, or a
sparse ring whose neighbours two steps apart do not match, which also splits
the model into parts that share a camera but no pair (Middlebury's temple
ring: three models and one image left over). Such an image still sees the
model's points through its tracks, so its pose follows from them as
incremental SfM registers its next image: P3P inside RANSAC (OpenCV,
seeded), then Levenberg-Marquardt on the inliers. Rounds repeat until no
image is added; each round's cameras triangulate new points for the next.

An image is accepted with COLMAP's defaults for absolute pose: at least 30
inliers within 4 px, and at least a quarter of its correspondences.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import projection_from_pose, through_lens
from ..tracks import Tracks
from ..viewgraph import ViewGraph
from ..model import Model
from ..recovery.triangulate import to_euclidean, triangulate
from .euclidean import shares_intrinsics
from .filtering import clean, pinhole_pixels

MIN_INLIERS = 30  # COLMAP's abs_pose_min_num_inliers
MIN_INLIER_RATIO = 0.25  # COLMAP's abs_pose_min_inlier_ratio
MAX_ERROR_PX = 4.0  # the threshold the model's own observations are held to (refine.filtering)


def register_remaining(model: Model, graph: ViewGraph, tracks: Tracks, seed: int = 0) -> tuple[Model, list[int]]:
    """`model` with every image that resection could add, and those images (in the order they were added).

    `tracks` are all the input's tracks (pixels as measured), of which the model's are a part. A model
    that is not metric, or has no image to add, is returned as it is.
    """
    if not model.metric or model.registered.all() or tracks.n_tracks == 0:
        return model, []
    g_of_track = _global_ids(model.tracks, tracks)
    added: list[int] = []
    for _ in range(model.n_images):
        X = np.full((tracks.n_tracks, 3), np.nan)
        ok = g_of_track >= 0
        X[g_of_track[ok]] = model.points[ok]
        new = _resect_round(model, tracks, X, seed)
        if not new:
            break
        added += [j for j, *_ in new]
        model = _with_cameras(model, new, graph, tracks)
        g_of_track = _global_ids(model.tracks, tracks)
    return model, added


def _global_ids(t: Tracks, tracks: Tracks) -> np.ndarray:
    """For each track of `t` (a part of `tracks`, renumbered), its id in `tracks`; -1 if none."""
    base = int(max(tracks.keypoint.max(initial=0), t.keypoint.max(initial=0))) + 1
    key = tracks.image.astype(np.int64) * base + tracks.keypoint
    order = np.argsort(key, kind="stable")
    mine = t.image.astype(np.int64) * base + t.keypoint
    pos = np.minimum(np.searchsorted(key[order], mine), len(key) - 1)
    hit = key[order][pos] == mine
    out = -np.ones(t.n_tracks, int)
    out[t.track[hit]] = tracks.track[order[pos[hit]]]
    return out


def _camera_K(model: Model, j: int) -> np.ndarray:
    """Image j's K: its own from the input (a calibration, EXIF), else the model's median focal length at j's
    image centre (a self-calibrated model knows the focal length of its registered images only).

    Where the registered images share one K and j has their size, j takes that K: a model of one camera
    stays one. With a K of its own, bundle adjustment would refine a focal length per image, and on the
    temple ring four resected images set the focal lengths drifting apart (1450 to 2500 px; 1520 is right).
    """
    reg = model.registered
    if reg.any() and shares_intrinsics(model) and np.all(model.sizes[j] == model.sizes[reg]):
        return model.K[reg][0].copy()
    if "metric_upgrade" not in model.info and np.all(np.isfinite(model.K[j])):
        return model.K[j]
    f = float(np.median(0.5 * (model.K[reg, 0, 0] + model.K[reg, 1, 1])))
    w, h = model.sizes[j]
    return np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])


def _radial(model: Model, j: int) -> float | None:
    """Image j's lens term: its own once registered, else the median of the model's (one lens is the usual case)."""
    r = model.info.get("radial")
    if r is None:
        return None
    r = np.asarray(r, float)
    return float(r[j]) if model.registered[j] else float(np.median(r[model.registered]))


def _resect_round(model: Model, tracks: Tracks, X: np.ndarray, seed: int) -> list[tuple]:
    """(image, R, C, K, lens term or None) of each unregistered image that resection accepts, from the points X
    (per global track)."""
    seen = ~model.registered[tracks.image] & np.all(np.isfinite(X[tracks.track]), axis=1)
    counts = np.bincount(tracks.image[seen], minlength=model.n_images)
    candidates = np.flatnonzero(counts >= MIN_INLIERS)
    out = []
    for j in candidates[np.argsort(-counts[candidates], kind="stable")]:  # a loop over images, not points
        obs = np.flatnonzero(seen & (tracks.image == j))
        K = _camera_K(model, j)
        xy = tracks.xy[obs]
        k = _radial(model, j)
        if k is not None:
            xy = through_lens(xy, K, k, distort=False)
        pts = X[tracks.track[obs]]
        good = np.all(np.isfinite(xy), axis=1)
        if good.sum() < MIN_INLIERS:
            continue
        pose = _absolute_pose(pts[good], xy[good], K, seed)
        if pose is not None and pose[2] >= max(MIN_INLIERS, MIN_INLIER_RATIO * good.sum()):
            out.append((int(j), pose[0], pose[1], K, k))
    return out


def _absolute_pose(X: np.ndarray, xy: np.ndarray, K: np.ndarray, seed: int):
    """(R, C, inliers) from 3D-2D correspondences, or None."""
    cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
    X = np.ascontiguousarray(X, np.float64)
    xy = np.ascontiguousarray(xy, np.float64)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, xy, K, None, iterationsCount=10000, reprojectionError=MAX_ERROR_PX,
                                                 confidence=0.9999, flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 4:
        return None
    inl = inl[:, 0]
    # to convergence: OpenCV's default stops at single precision (1e-8 of the scene off on exact data)
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], xy[inl], K, None, rvec, tvec,
                                      criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-15))
    R = cv2.Rodrigues(rvec)[0]
    t = tvec[:, 0]
    proj = (X @ R.T + t) @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - xy, axis=1)
    inliers = int(np.sum((err <= MAX_ERROR_PX) & (proj[:, 2] > 0)))
    return R, -R.T @ t, inliers


def _with_cameras(model: Model, new: list, graph: ViewGraph, tracks: Tracks) -> Model:
    """The model with the new cameras, its points triangulated again from every registered image's observations."""
    registered = model.registered.copy()
    K = model.K.copy()
    R, C, P = model.R.copy(), model.C.copy(), model.P.copy()
    info = dict(model.info)
    radial = None if info.get("radial") is None else np.asarray(info["radial"], float).copy()
    for j, Rj, Cj, Kj, kj in new:
        K[j] = Kj
        if radial is not None:
            radial[j] = kj
        registered[j] = True
        R[j], C[j] = Rj, Cj
    idx = np.flatnonzero(registered)
    P[idx] = projection_from_pose(K[idx], R[idx], C[idx])
    if radial is not None:
        info["radial"] = radial
    t = tracks.restrict_images(registered, min_length=2)
    xy = pinhole_pixels(t, K, radial)  # the model's observations are as a pinhole would see them
    ok = np.all(np.isfinite(xy), axis=1)  # beyond the lens model's fold
    t = Tracks(t.track[ok], t.image[ok], t.keypoint[ok], xy[ok], t.n_tracks)
    X = to_euclidean(triangulate(P, t, registered)[0])
    finite = np.all(np.isfinite(X), axis=1)
    t, X = t.select(finite), X[finite]
    grown = Model(model.names, model.sizes, registered, P, X, t, K=K, R=R, C=C, colors=graph.track_colors(t),
                  metric=True, info=info)
    return clean(grown, max_error_px=MAX_ERROR_PX)
