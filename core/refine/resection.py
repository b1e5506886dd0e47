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

An image that sees fewer points than that, but has a verified pair with a
registered image, is anchored on the pair, as global SfM places it: the
pair's relative pose gives five of the six degrees of freedom, and the
points the distance. It is accepted with the same 5 inliers per degree of
freedom (30 / 6), so 5 points, and a pair of 25 matches; and refused when
its points pull it off its pair, one of the two being wrong. On the temple ring
the images beside the split see 7 and 2 of the model's points and none
could be placed; anchored, each one placed gives the next its points, and
all 16 are registered.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ..geometry import projection_from_pose, sampson, skew, through_lens
from ..tracks import Tracks
from ..viewgraph import ViewGraph
from ..model import Model
from ..recovery.triangulate import to_euclidean, triangulate
from .euclidean import shares_intrinsics
from .filtering import clean, pinhole_pixels

MIN_INLIERS = 30  # COLMAP's abs_pose_min_num_inliers
MIN_INLIERS_PER_DOF = MIN_INLIERS // 6  # the same, per degree of freedom of the pose
PAIR_MIN_INLIERS = 5 * MIN_INLIERS_PER_DOF  # a relative pose has five
MIN_INLIER_RATIO = 0.25  # COLMAP's abs_pose_min_inlier_ratio
PAIR_FIT_FACTOR = 2.0  # an anchored image's pair may fit it at most this much worse than the pair's own F
PAIR_FIT_FLOOR_PX = 1e-3  # far below any measurement's noise: exact data is not held to its rounding
MAX_ERROR_PX = 4.0  # the threshold the model's own observations are held to (refine.filtering)
MAX_DISTANCES = 256  # candidate distances an anchored image's points vote on, spread over their range


def register_remaining(model: Model, graph: ViewGraph, tracks: Tracks, seed: int = 0) -> tuple[Model, list[int]]:
    """`model` with every image that resection could add, and those images (in the order they were added).

    `tracks` are all the input's tracks (pixels as measured), of which the model's are a part. A model
    that is not metric, or has no image to add, is returned as it is. The model's info lists under
    "anchored" the images that a verified pair placed (the others P3P placed).
    """
    if not model.metric or model.registered.all() or tracks.n_tracks == 0:
        return model, []
    g_of_track = _global_ids(model.tracks, tracks)
    added: list[int] = []
    for _ in range(model.n_images):
        X = np.full((tracks.n_tracks, 3), np.nan)
        ok = g_of_track >= 0
        X[g_of_track[ok]] = model.points[ok]
        new = _resect_round(model, graph, tracks, X, seed)
        if not new:
            break
        added += [j for j, *_ in new]
        model = _with_cameras(model, new, graph, tracks)
        anchored = [j for j, *_, on_pair in new if on_pair]
        if anchored:
            model = replace(model, info=dict(model.info, anchored=list(model.info.get("anchored", [])) + anchored))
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


def _resect_round(model: Model, graph: ViewGraph, tracks: Tracks, X: np.ndarray, seed: int) -> list[tuple]:
    """(image, R, C, K, lens term or None, anchored) of each unregistered image that resection accepts, from the
    points X (per global track): by P3P where it sees enough of them, else anchored on a verified pair."""
    seen = ~model.registered[tracks.image] & np.all(np.isfinite(X[tracks.track]), axis=1)
    counts = np.bincount(tracks.image[seen], minlength=model.n_images)
    candidates = np.flatnonzero(counts >= MIN_INLIERS_PER_DOF)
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
        need = max(MIN_INLIERS, MIN_INLIER_RATIO * good.sum())
        pose = _absolute_pose(pts[good], xy[good], K, seed) if good.sum() >= MIN_INLIERS else None
        on_pair = pose is None or pose[2] < need
        if on_pair:
            pose = _anchored_pose(model, graph, j, pts[good], xy[good], K, k)
            need = max(MIN_INLIERS_PER_DOF, MIN_INLIER_RATIO * good.sum())
        if pose is not None and pose[2] >= need:
            out.append((int(j), pose[0], pose[1], K, k, on_pair))
    return out


def _anchored_pose(model: Model, graph: ViewGraph, j: int, X: np.ndarray, xy: np.ndarray, K: np.ndarray,
                   k: float | None):
    """(R, C, inliers) of image j from its verified pairs with registered images, or None.

    Each pair's relative pose, its verified F read through the model's cameras, gives j's
    rotation and the direction from the registered C_i to C_j; the points
    that j sees give the one degree of freedom left, the distance, each point on its own
    (the candidate most of them agree with wins). From the pair whose start most points
    agree with (then the one of most matches), the pose is polished on all the evidence
    at once: the points' reprojection and every such pair's epipolar error. The inliers
    counted are the points'.

    Refused when the polish pulled j off its anchor pair: the pair's matches then fit
    the pose over PAIR_FIT_FACTOR times worse (median Sampson error) than the pair's own
    F, which has more freedom and should fit only a little better. Then the points and
    the pair disagree, and one of them is wrong. On the castle, 100_7110's only pair
    (32 matches, 0.19 px under its F) went to 1.05 px, 5.5 times, and the pose was
    6.3 degrees from where Linea with COLMAP's SIFT puts it (1.3 from GLOMAP's); the
    temple images anchored and kept stayed within 1.4 times.
    """
    u = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(K).T  # j's rays, in its own frame
    starts, pairs = [], []
    for p in np.flatnonzero(np.any(graph.pairs == j, axis=1) & (graph.n_inliers >= PAIR_MIN_INLIERS)):
        i = int(graph.pairs[p, 0] + graph.pairs[p, 1] - j)
        pose = _pair_pose(model, graph, p, i, j, K, k) if model.registered[i] else None
        if pose is None:
            continue
        Rj, d, n_i, n_j, own_fit = pose
        pairs.append((model.R[i], model.C[i], n_i, n_j))
        # the ray u of a point X seen from C_i + s d: (R_j (X - C_i) - s R_j d) x u = 0, solved for s
        a = np.cross((X - model.C[i]) @ Rj.T, u)
        b = np.cross(Rj @ d, u)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.einsum("ij,ij->i", a, b) / np.einsum("ij,ij->i", b, b)  # each point's distance
        s = np.sort(s[np.isfinite(s) & (s > 0)])
        s = s[np.linspace(0, len(s) - 1, min(len(s), MAX_DISTANCES)).astype(int)]  # votes cost points x distances
        if len(s):
            votes = np.sum(_point_errors(Rj, model.C[i] + s[:, None] * d, X, xy, K) <= MAX_ERROR_PX, axis=1)
            c = int(np.argmax(votes))
            starts.append((int(votes[c]), len(n_i), Rj, model.C[i] + s[c] * d, pairs[-1], own_fit))
    if not starts:
        return None
    _, _, R0, C0, (R_i, C_i, n_i, n_j), own_fit = max(starts, key=lambda v: v[:2])
    R, C = _polish(R0, C0, X, xy, K, pairs)
    fit = float(np.median(np.abs(sampson(_essential(R_i, C_i, R, C), n_i, n_j)))) * 0.5 * (K[0, 0] + K[1, 1])
    if fit > PAIR_FIT_FACTOR * max(own_fit, PAIR_FIT_FLOOR_PX):  # the points pulled j off its own pair
        return None
    return R, C, _inliers(R, C, X, xy, K)


def _inliers(R: np.ndarray, C: np.ndarray, X: np.ndarray, xy: np.ndarray, K: np.ndarray) -> int:
    """How many of the points reproject within MAX_ERROR_PX, in front of the camera (R, C)."""
    return int(np.sum(_point_errors(R, C[None], X, xy, K)[0] <= MAX_ERROR_PX))


def _point_errors(R: np.ndarray, C: np.ndarray, X: np.ndarray, xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(len(C), len(X)) pixel errors of the points for each centre C (c, 3), inf behind the camera."""
    cam = np.einsum("ab,cpb->cpa", K @ R, X[None] - C[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(cam[..., :2] / cam[..., 2:] - xy[None], axis=2)
    return np.where(cam[..., 2] > 0, err, np.inf)


def _polish(R0: np.ndarray, C0: np.ndarray, X: np.ndarray, xy: np.ndarray, K: np.ndarray,
            pairs: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """R, C of image j minimising, robustly and in pixels, its points' reprojection and the Sampson error of
    its matches with each registered image i of `pairs` ((R_i, C_i, normalised coordinates in i and in j)),
    from (R0, C0)."""
    from scipy.optimize import least_squares

    f = 0.5 * (K[0, 0] + K[1, 1])

    def residuals(v):
        R = cv2.Rodrigues(v[:3])[0] @ R0
        C = C0 + v[3:]
        cam = (X - C) @ (K @ R).T
        return np.concatenate([(cam[:, :2] / cam[:, 2:] - xy).ravel()]
                              + [f * sampson(_essential(R_i, C_i, R, C), n_i, n_j) for R_i, C_i, n_i, n_j in pairs])

    sol = least_squares(residuals, np.zeros(6), loss="soft_l1", f_scale=MAX_ERROR_PX / 4, x_scale="jac")
    return cv2.Rodrigues(sol.x[:3])[0] @ R0, C0 + sol.x[3:]


def _essential(R_i: np.ndarray, C_i: np.ndarray, R_j: np.ndarray, C_j: np.ndarray) -> np.ndarray:
    """E with n_i^T E n_j = 0 between two calibrated cameras."""
    return (skew(R_j @ (C_i - C_j)) @ R_j @ R_i.T).T


def _pair_pose(model: Model, graph: ViewGraph, p: int, i: int, j: int, K_j: np.ndarray, k_j: float | None):
    """(R_j, unit direction from C_i to C_j) in the model's frame, the normalised coordinates of pair p's
    inliers in i and j (through the model's K and lens terms), and the median Sampson error (px) of those
    inliers under the pair's own F; or None.

    The pose is pair p's verified F read through the model's K (which BA may have refined since), its sign
    chosen by cheirality.
    """
    x_i, x_j = graph.inlier_points(p)
    F = np.asarray(graph.F[p])  # x_a^T F x_b = 0 for the pair (a, b), a < b
    if graph.pairs[p, 0] != i:
        x_i, x_j, F = x_j, x_i, F.T
    own_fit = float(np.median(np.abs(sampson(F, x_i, x_j)))) if len(x_i) else np.inf
    E = K_j.T @ F.T @ model.K[i]  # n_j^T E n_i = 0
    k_i = _radial(model, i)
    if k_i is not None:
        x_i = through_lens(x_i, model.K[i], k_i, distort=False)
    if k_j is not None:
        x_j = through_lens(x_j, K_j, k_j, distort=False)
    n_i = (np.c_[x_i, np.ones(len(x_i))] @ np.linalg.inv(model.K[i]).T)[:, :2]
    n_j = (np.c_[x_j, np.ones(len(x_j))] @ np.linalg.inv(K_j).T)[:, :2]
    ok = np.all(np.isfinite(n_i), axis=1) & np.all(np.isfinite(n_j), axis=1)
    if ok.sum() < PAIR_MIN_INLIERS or not np.all(np.isfinite(E)):
        return None
    n_i, n_j = np.ascontiguousarray(n_i[ok]), np.ascontiguousarray(n_j[ok])
    n_front, R, t, _ = cv2.recoverPose(E / np.linalg.norm(E), n_i, n_j, np.eye(3))
    if n_front < PAIR_MIN_INLIERS:
        return None
    R_i = model.R[i]
    return R @ R_i, -R_i.T @ R.T @ t[:, 0], n_i, n_j, own_fit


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
    C = -R.T @ tvec[:, 0]
    return R, C, _inliers(R, C, X, xy, K)


def _with_cameras(model: Model, new: list, graph: ViewGraph, tracks: Tracks) -> Model:
    """The model with the new cameras, its points triangulated again from every registered image's observations."""
    registered = model.registered.copy()
    K = model.K.copy()
    R, C, P = model.R.copy(), model.C.copy(), model.P.copy()
    info = dict(model.info)
    radial = None if info.get("radial") is None else np.asarray(info["radial"], float).copy()
    for j, Rj, Cj, Kj, kj, _ in new:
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
