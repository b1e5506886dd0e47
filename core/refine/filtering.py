"""Which observations and points a model keeps: the usual SfM hygiene around BA.

A point is kept when it is in front of its cameras (metric models), seen
under a large enough triangulation angle, and each of its observations
reprojects within a threshold; observations that fail are dropped and the
point is triangulated again from the rest (before BA; after it, BA's point
stays). The mean reprojection error of a model is only meaningful after
this: a handful of points behind a camera or at infinity can otherwise make
it thousands of pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import normalised_points, rotation_angle_deg, through_lens, unit_frobenius
from ..model import Model
from ..poses import relative_poses
from ..recovery.stitch import group_median
from ..recovery.triangulate import depths, reprojection_distances, to_euclidean, triangulate
from ..tracks import Tracks
from ..viewgraph import ViewGraph, pair_correspondences


def observation_errors(model: Model, X: np.ndarray) -> np.ndarray:
    return pixel_errors(model.P, model.tracks, X)


def pixel_errors(P: np.ndarray, t, X: np.ndarray) -> np.ndarray:
    """Reprojection error of every observation of `t` (inf where it cannot be projected)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        e = reprojection_distances(P, np.c_[X, np.ones(len(X))], t.image, t.track, t.xy)
    return np.where(np.isfinite(e), e, np.inf)


def pinhole_pixels(t: Tracks, K: np.ndarray | None, radial: np.ndarray | None) -> np.ndarray:
    """The observations' pixels as a pinhole would see them: each image's through its own lens term (a copy;
    NaN beyond the lens model's fold), or as they are without one."""
    xy = t.xy.copy()
    if radial is not None and K is not None:
        for i in np.unique(t.image):  # a loop over images, not points
            seen = t.image == i
            xy[seen] = through_lens(xy[seen], K[i], float(radial[i]), distort=False)
    return xy


@dataclass
class AllObservations:
    """A model's reprojection error over every observation of its registered images (EVALUATION.md), beside
    the error over the inliers its cleaning kept, and what that cleaning removed."""

    errors: np.ndarray  # (k,) pixels: each observation, in a registered image, of a track seen twice there
    inlier_errors: np.ndarray  # the model's own observations
    observations_removed: int
    points_removed: int  # input tracks the model has no point for
    unprojectable: int  # observations of a point at infinity, or of rays that meet nowhere (not in `errors`)

    @property
    def mean(self) -> float:
        return float(self.errors.mean()) if len(self.errors) else float("nan")


def all_observation_errors(model: Model, tracks: Tracks) -> AllObservations:
    """Reprojection errors of `model` over all observations in `tracks` (the input's) of its registered images.

    An observation the cleaning dropped is measured against its track's point in the model; a track the model
    dropped whole is triangulated from its observations with the model's cameras. Only tracks seen by two or
    more registered images count: one view has no point to project. A model with a lens has its tracks
    undistorted (`Model.tracks`), so the input's pixels go through the same lens first.
    """
    inlier = model.reprojection_errors()
    t = tracks.restrict_images(model.registered)
    t = replace(t, xy=pinhole_pixels(t, model.K, model.info.get("radial")))
    # an input track's point in the model, found through the (image, keypoint) of any of its observations
    mt = model.tracks
    stride = int(max(t.keypoint.max(initial=0), mt.keypoint.max(initial=0))) + 1
    model_keys = mt.image.astype(np.int64) * stride + mt.keypoint
    order = np.argsort(model_keys)
    keys = t.image.astype(np.int64) * stride + t.keypoint
    pos = np.minimum(np.searchsorted(model_keys[order], keys), max(len(order) - 1, 0))
    found = model_keys[order][pos] == keys if len(order) else np.zeros(len(keys), bool)
    point_of = -np.ones(t.n_tracks, np.int64)
    point_of[t.track[found]] = mt.track[order[pos[found]]]
    has = point_of >= 0
    X = np.full((t.n_tracks, 3), np.nan)
    X[has] = model.points[point_of[has]]
    if not has.all():
        Xh, _ = triangulate(model.P, t.select(~has), model.registered)
        X[~has] = to_euclidean(Xh)
    e = pixel_errors(model.P, t, X)
    ok = np.isfinite(e)
    return AllObservations(e[ok], inlier, int(len(e) - len(inlier)), int(np.count_nonzero(~has)),
                           int(np.count_nonzero(~ok)))


def triangulation_angles(model: Model, X: np.ndarray) -> np.ndarray:
    """Per track, the largest angle (degrees) between the rays of two of its views (metric models)."""
    t = model.tracks
    rays = X[t.track] - model.C[t.image]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    # the angle to the track's mean ray, doubled, bounds the widest pair from below
    mean = np.zeros((t.n_tracks, 3))
    np.add.at(mean, t.track, rays)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    ang = np.degrees(np.arccos(np.clip(np.sum(rays * mean[t.track], axis=1), -1.0, 1.0)))
    out = np.zeros(t.n_tracks)
    np.maximum.at(out, t.track, ang)
    return 2.0 * out


def clean(model: Model, max_error_px: float = 4.0, min_angle_deg: float = 0.5, rounds: int = 2,
          retriangulate: bool = True) -> Model:
    """A copy of `model` without bad observations and points (see the module docstring).

    After BA (`retriangulate=False`) the points that stay keep BA's coordinates: a linear triangulation
    from the pixels is worse than BA's optimum (a 300-frame KITTI window, tracks of 37 views: 0.97 px
    mean reprojection error against BA's 0.61).
    """
    m = model
    for _ in range(rounds):
        if m.tracks.n_tracks == 0:
            break
        X = m.points
        err = observation_errors(m, X)
        ok = err <= max_error_px
        if m.metric:  # in front of the camera: for the observations that project at all
            Xh = np.c_[X, np.ones(len(X))]
            k = np.flatnonzero(ok)
            ok[k] &= depths(m.P, Xh, m.tracks.image[k], m.tracks.track[k]) > 0
        t2 = m.tracks.observations(ok)
        long_enough = t2.lengths >= 2
        colors = m.colors
        t2 = t2.select(long_enough)
        if colors is not None:
            colors = colors[long_enough]
        X2 = to_euclidean(triangulate(m.P, t2, m.registered)[0]) if retriangulate else m.points[long_enough]
        good = np.all(np.isfinite(X2), axis=1)
        m = Model(m.names, m.sizes, m.registered, m.P, X2, t2, K=m.K, R=m.R, C=m.C, colors=colors,
                  metric=m.metric, info=m.info)
        if m.metric:
            good &= triangulation_angles(m, X2) >= min_angle_deg
        m = _keep_points(m, good)
        if np.all(ok):
            break
    return m


# equations per unknown a camera needs before it counts as registered: each observation gives two
# equations, a pose has 6 unknowns (7 with its own focal length), so 3x redundancy is 9 (11) observations:
# enough for the residuals to say something about the pose. (5x left out two cameras of the Dino 319
# track file that see 13 and 14 points and that the paper registers.)
CAMERA_REDUNDANCY = 3.0
MIN_MODEL_CAMERAS = 3  # fewer cannot be told from a two-view reconstruction


def min_observations(focal_per_camera: bool = False) -> int:
    """Observations of model points a camera needs to be registered (see CAMERA_REDUNDANCY)."""
    return int(np.ceil(CAMERA_REDUNDANCY * (7 if focal_per_camera else 6) / 2))


def drop_weak_cameras(model: Model, min_obs: int) -> Model:
    """`model` without the cameras that see fewer than `min_obs` of its points (each seen by two or more of the
    cameras kept), repeated until every camera left passes: a camera held by a handful of observations is not
    registered, however small their reprojection error."""
    m = model
    while True:
        t = m.tracks
        finite = np.all(np.isfinite(m.points), axis=1) if len(m.points) else np.zeros(0, bool)
        seen = m.registered[t.image] & finite[t.track]
        views = np.bincount(t.track[seen], minlength=t.n_tracks)
        counts = np.bincount(t.image[seen & (views[t.track] >= 2)], minlength=m.n_images)
        weak = m.registered & (counts < min_obs)
        if not weak.any():
            return m
        m = unregister(m, weak)


def unregister(model: Model, cameras: np.ndarray) -> Model:
    """`model` with the cameras flagged in `cameras` (n,) no longer registered (their P NaN)."""
    P = model.P.copy()
    P[cameras] = np.nan
    return replace(model, registered=model.registered & ~cameras, P=P)


# a camera whose observations' median error is above both of these does not fit its points: on Sphinx (70
# images, uncalibrated, the ADMM stopped at 120 iterations) four cameras with 24 to 132 observations were
# left at 1.8 to 3.7 px after the projective BA, where the model's median was 0.21 px and no other camera's
# passed 0.46 px (2.2 times), and they alone turned the self-calibration's focal length from 2314 px to 13 px
MISFIT_FACTOR = 5.0  # times the median over all of the model's observations
MISFIT_MIN_PX = 1.0


def misfit_cameras(P: np.ndarray, t: Tracks, X: np.ndarray, registered: np.ndarray) -> np.ndarray:
    """(n,) the registered cameras whose median reprojection error is over MISFIT_FACTOR times the model's
    median and over MISFIT_MIN_PX: cameras that bundle adjustment left in a wrong place."""
    e = pixel_errors(P, t, X)
    seen = registered[t.image] & np.isfinite(e)
    out = np.zeros(len(P), bool)
    if not seen.any():
        return out
    cams = np.unique(t.image[seen])
    med = group_median(t.image[seen], e[seen][:, None], cams)[:, 0]
    limit = max(MISFIT_FACTOR * float(np.median(e[seen])), MISFIT_MIN_PX)
    out[cams[med > limit]] = True
    return out


# COLMAP's mapper filters images with abnormal camera parameters by these bounds (min_focal_length_ratio,
# max_focal_length_ratio, max_extra_param): a focal length outside them, relative to the image's long side,
# is no lens, and the model around it is degenerate (a self-calibration that collapsed to f ~ 0 still
# reprojected at 0.37 px on the temple ring)
MIN_FOCAL_RATIO = 0.1
MAX_FOCAL_RATIO = 10.0
MAX_RADIAL = 1.0


def abnormal_cameras(model: Model) -> np.ndarray:
    """(n,) the registered cameras whose focal length or lens term is outside COLMAP's bounds."""
    if model.K is None or not model.metric:
        return np.zeros(model.n_images, bool)
    f = 0.5 * (model.K[:, 0, 0] + model.K[:, 1, 1]) / np.maximum(model.sizes.max(axis=1), 1.0)
    bad = ~((f >= MIN_FOCAL_RATIO) & (f <= MAX_FOCAL_RATIO))
    radial = model.info.get("radial")
    if radial is not None:
        bad |= ~(np.abs(np.asarray(radial, float)) <= MAX_RADIAL)
    return model.registered & bad


# A camera against its own verified pairs: each pair's relative rotation from its two-view geometry (F read
# through the model's K) beside the model's. A camera in the right place agrees to the pairs' accuracy plus
# what an error in K turns into: medians of 0.7 to 3.5 degrees on the self-calibrated temple ring (its focal
# length 13 % off), up to 5.1 on the House track file. A camera that the model put in another solution is
# tens of degrees off however well its few points reproject: 32 and 97 degrees on the ring, in a model at
# 0.17 px. The bound sits three times above the first and twice below the second.
MAX_PAIR_DISAGREEMENT_DEG = 15.0


def cameras_against_pairs(model: Model, graph: ViewGraph, min_inliers: int,
                          max_deg: float = MAX_PAIR_DISAGREEMENT_DEG) -> np.ndarray:
    """(n,) the registered cameras whose rotation disagrees with their verified pairs' own by more than max_deg.

    Only pairs with `min_inliers` verified matches count (the cover's rule for a pair whose tensor can be
    trusted: on the House track file, pairs of 7 to 11 matches were 26 to 79 degrees off a model within
    0.36 px). A camera's disagreement is the lower median over its pairs with another registered camera: it is
    condemned only when more than half of them disagree, so one wrong neighbour (or one wrong pair) does not
    condemn it, even of two (the temple ring's templeSR0003: 1 degree off its pair of 88 matches, 44 off its
    pair of 19, which alone had made the median 23).
    """
    reg = model.registered
    none = np.zeros(model.n_images, bool)
    if not model.metric or model.R is None or model.K is None or graph.n_images != model.n_images:
        return none
    pid = np.flatnonzero(reg[graph.pairs[:, 0]] & reg[graph.pairs[:, 1]] & (graph.n_inliers >= min_inliers))
    if not len(pid):
        return none
    owner, xi, xj = pair_correspondences(graph, pid, 200, 0)
    i, j = graph.pairs[pid, 0], graph.pairs[pid, 1]
    K = model.K
    E = np.einsum("pba,pbc,pcd->pad", K[i], np.asarray(graph.F)[pid], K[j])
    N = np.repeat(np.eye(3)[None], model.n_images, 0)
    N[reg] = np.linalg.inv(K[reg])
    R_pair, _, _ = relative_poses(unit_frobenius(E), owner, normalised_points(N, i[owner], xi),
                                  normalised_points(N, j[owner], xj))
    R_model = model.R[i] @ np.swapaxes(model.R[j], 1, 2)
    off = rotation_angle_deg(np.swapaxes(R_model, 1, 2) @ R_pair)
    cam = np.r_[i, j]
    seen = np.unique(cam)
    median = np.zeros(model.n_images)  # a camera without such pairs is not judged
    median[seen] = group_median(cam, np.r_[off, off][:, None], seen, lower=True)[:, 0]
    return reg & (median > max_deg)


def _keep_points(m: Model, good: np.ndarray) -> Model:
    return Model(m.names, m.sizes, m.registered, m.P, m.points[good], m.tracks.select(good), K=m.K, R=m.R, C=m.C,
                 colors=None if m.colors is None else m.colors[good], metric=m.metric, info=m.info)
