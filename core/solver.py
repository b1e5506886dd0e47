"""From verified pairwise tensors and tracks to cameras: cover, averaging, recovery.

This is the heart of Linea, shared by every input (images, COLMAP databases,
track files, synthetic scenes). Each step is a plain function that
`core.pipeline` calls as a stage:

    choose_method -> build_cover -> add_virtual_cameras -> average_tensors -> recover_models
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .averaging.admm import AveragingOptions, AveragingResult, average
from .averaging.virtual import VirtualCameras, build_virtual_cameras, choose_matches
from .errors import Cancelled, InputError, ReconstructionError
from .geometry import normalised_points, projection_from_pose, unit_frobenius
from .graph.collinearity import triplet_epipoles
from .graph.cover import CoverOptions, TripletCover, measure_triplets, spanning_tree_union, triangles
from .graph.triplet_graph import triplets_in
from .methods import METHODS, R4, VC
from .model import Model
from .nview import PairBlocks, hartley_normalisers, normalise_blocks
from .poses import relative_poses
from .recovery.one_line import baseline_spread_deg
from .recovery.positions import refine_positions
from .recovery.rotations import average_rotations
from .recovery.stitch import Stitched, group_median, stitch
from .recovery.triangulate import depths, to_euclidean, triangulate
from .recovery.triplets import recover_euclidean, recover_projective
from .refine.filtering import clean, observation_errors, pixel_errors
from .tracks import MIN_SHARED_POINTS, Tracks, tied_groups, triplet_correspondences
from .viewgraph import ViewGraph, pair_correspondences

log = logging.getLogger(__name__)

# Calibrated refinement after the paper's chain (averaged tensors -> cameras per triplet -> stitching),
# each step adding to the one before: none is the paper's chain alone; rotations also uses each pair's
# measured rotation in the triplets and re-averages rotations over every verified pair
# (recovery/rotations.py); tracks also re-solves the centres from all tracks (recovery/positions.py),
# kept when they reproject better and keep the triplets' shapes.
REFINE_STEPS = ("none", "rotations", "tracks")
# VC's virtual cameras: "auto" builds them except where they are measured to change nothing, that is on
# calibrated input whose centres are re-solved from all tracks (see `builds_virtual_cameras`)
VIRTUAL_CAMERAS = ("auto", "on", "off")
# whether a collinear triplet that has a virtual camera is averaged itself as well, or only recovered and
# stitched, its pairs then averaged through its virtual camera's three triplets: "auto" is off on
# calibrated input and on uncalibrated (see `averages_collinear_triplets`)
AVERAGE_COLLINEAR = ("auto", "on", "off")


@dataclass(frozen=True)
class SolverOptions:
    cover: CoverOptions = field(default_factory=CoverOptions)
    averaging: AveragingOptions = field(default_factory=AveragingOptions)
    max_pair_matches: int = 200  # 2-view inliers per pair used for cheirality
    max_triplet_matches: int = 300  # 3-view matches per triplet for the collinear parameter
    average_collinear_triplets: str = "auto"  # one of AVERAGE_COLLINEAR (VC with virtual cameras only)
    virtual_cameras: str = "auto"  # one of VIRTUAL_CAMERAS (VC only)
    refine: str = "tracks"  # one of REFINE_STEPS (calibrated input)

    def __post_init__(self):
        if self.refine not in REFINE_STEPS:
            raise ValueError(f"unknown refinement {self.refine!r}: one of {', '.join(REFINE_STEPS)}")
        if isinstance(self.virtual_cameras, bool):  # projects saved before "auto" existed
            object.__setattr__(self, "virtual_cameras", "on" if self.virtual_cameras else "off")
        if self.virtual_cameras not in VIRTUAL_CAMERAS:
            raise ValueError(f"unknown virtual camera setting {self.virtual_cameras!r}: one of {', '.join(VIRTUAL_CAMERAS)}")
        if isinstance(self.average_collinear_triplets, bool):  # projects saved when it was a flag (True: averaged)
            object.__setattr__(self, "average_collinear_triplets", "on" if self.average_collinear_triplets else "off")
        if self.average_collinear_triplets not in AVERAGE_COLLINEAR:
            raise ValueError(f"unknown setting for averaging collinear triplets {self.average_collinear_triplets!r}: "
                             f"one of {', '.join(AVERAGE_COLLINEAR)}")


def builds_virtual_cameras(options: SolverOptions, calibrated: bool) -> bool:
    """Whether VC builds its virtual cameras for input that is (or is not) calibrated.

    "auto" leaves them out of calibrated runs that re-solve the centres from
    all tracks (the default): there a collinear triplet's position along its
    line already comes from all its 3-view matches, of which a virtual camera
    holds one, and the re-solve from tracks decides the result. `linea
    benchmark ablation` measured the same errors with and without them on
    the synthetic line, KITTI and mixed scenes (3 seeds) and on KITTI 06, in
    1.9 to 2.8 times the time (README, "Ablation"). Everywhere else
    (uncalibrated input, the paper's chain alone) they are built, as the
    paper does.
    """
    if options.virtual_cameras != "auto":
        return options.virtual_cameras == "on"
    return not (calibrated and options.refine == "tracks")


def averages_collinear_triplets(options: SolverOptions, calibrated: bool) -> bool:
    """Whether a collinear triplet with a virtual camera is averaged itself, besides its virtual triplets.

    A collinear triplet's consistent matrix has rank 4 (Theorems 1 and 2), so
    on the rank-6 sets its third pair of eigenvalues is noise: its
    projection follows that noise, the ADMM stalls above its tolerance, and
    the triplet pulls its pairs towards it. Its three virtual triplets cover
    the same pairs in general position, which is what the paper adds them
    for. Calibrated, leaving it out of the averaging (it is still recovered
    from all its 3-view matches and stitched) lowered the error of the
    paper's chain on 26 of 36 synthetic runs (line, KITTI-like, mixed; seeds
    0 to 11, of which 0 to 5 chose it) and on 11 of the 17 real KITTI 06
    sub-sequences, and cut the ADMM's iterations (92 to 10 at 20 cameras).
    Uncalibrated, the collinearity test
    runs on F through guessed intrinsics and flags triplets that are far
    from a line (607 of Sphinx's 715): leaving those out lost constraints
    that the averaging needs (Sphinx's track file went from 0.43 to 0.65 px
    after BA), so they stay in (README, "Ablation").
    """
    if options.average_collinear_triplets != "auto":
        return options.average_collinear_triplets == "on"
    return not calibrated


@dataclass
class Averaged:
    """The averaging stage's output: enriched blocks, triplets used and the ADMM record."""

    method: str  # the averaging setting (gpsfm, gesfm, r4f, r4e)
    calibrated: bool
    N: np.ndarray  # (n, 3, 3) per-image normalisation (pixels -> normalised)
    measured: PairBlocks  # normalised measured blocks over images + virtual nodes
    triplets: np.ndarray  # (t, 3) triplets averaged, recovered or both
    collinear: np.ndarray  # (t,) recovered with the collinear method
    recover: np.ndarray  # (t,) used for recovery and stitching
    result: AveragingResult  # its per-triplet arrays follow triplets[averaged]
    virtual: VirtualCameras | None = None
    averaged: np.ndarray | None = None  # (t,) averaged by the ADMM (None: all, as in results saved before it)

    def __post_init__(self):
        if self.averaged is None:
            self.averaged = np.ones(len(self.triplets), bool)

    @property
    def rank4(self) -> bool:
        """R4's blocks: forced to collinear geometry, over one chain of consecutive triplets."""
        return self.method in ("r4e", "r4f")


def calibrated_path(graph: ViewGraph, method: str) -> bool:
    """Whether the method runs on E (calibrated) or F for this graph."""
    m = METHODS[method]
    if m.needs_calibration and not graph.calibrated:
        raise InputError(f"{method} averages essential matrices and needs calibrated images (give --calibration "
                         "or --focal)")
    return m.on_essentials(graph.calibrated)


def choose_method(graph: ViewGraph, options: CoverOptions = CoverOptions(), seed: int = 0) -> tuple[str, dict]:
    """`auto`: R4 for uncalibrated input whose whole set of cameras is on one line, VC otherwise.

    One line means the whole set held to the triplets' own tolerance (their
    angle threshold): every camera's baselines, by their median, within that
    angle of one axis (`recovery/one_line.py`). It is measured when most
    candidate triplets are collinear, not only when all are: the per-triplet
    test misjudges a triplet near its threshold. On every fifth of KITTI 06's
    first 50 frames (a straight road, baselines within 1.4 deg of one line)
    one of 105 came out in general position on an AMD EPYC machine, where
    OpenCV's SIFT keypoints differ in their last digits from other CPUs' (its
    dispatch level changes them), so auto picked VC there and its
    self-calibration failed (R4: 804 px before BA, the truth 707 px), where
    the same test had passed elsewhere. Calibrated input always gets VC: with the
    centres re-solved from the tracks R4 was never measured better there
    (the same errors to four decimals on the synthetic line and KITTI
    scenes, 3 seeds), and on a straight 300-camera KITTI window its one
    chain of triplets drifted apart (161 of 300 registered, 38 m off; VC:
    all, 0.10 m). Returns the pick and why.
    """
    n = graph.n_images
    strong = graph.n_inliers >= options.min_inliers
    pairs = graph.pairs[strong]
    w = 1.0 / np.maximum(graph.n_inliers[strong], 1)
    k = options.n_trees_e if graph.calibrated else options.n_trees_f
    cand = triangles(pairs[spanning_tree_union(pairs, w, n, k)], n)
    if len(cand) == 0:
        raise ReconstructionError("the viewing graph has no triplet of mutually matched images")
    ratio, cos, col = measure_triplets(graph, cand, options)
    frac = float(col.mean())
    limit = float(np.degrees(np.arccos(options.angle_cos_threshold)))
    # calibrated input gets VC either way: its spread is only measured, for the report, when every triplet is
    # collinear (as before), which spares large calibrated graphs the rotation averaging it takes
    measured = frac == 1.0 or (frac > 0.5 and not graph.calibrated)
    spread = baseline_spread_deg(graph, options.min_inliers, seed) if measured else None
    one_line = spread is not None and spread <= limit
    method = R4.name if one_line and not graph.calibrated else VC.name
    general = f"{(~col).sum()} of {len(col)} candidate triplets are in general position"
    lead = "every candidate triplet is collinear" if frac == 1.0 else general + " by their own test"
    if spread is None:
        why = general
    elif not one_line:
        why = (f"{lead}, but the cameras are not on one line: a camera's baselines are {spread:.1f} deg off the "
               "set's axis (an arc, a turn or a loop; R4 assumes one line)")
    elif method == VC.name:
        why = (f"the cameras are on one line (every camera's baselines within {spread:.1f} deg of it), and the "
               "input is calibrated: there VC is as accurate as R4 and holds long sequences, where R4 drifts")
    else:
        why = f"{lead}, and every camera's baselines are within {spread:.1f} deg of one line"
    return method, {
        "picked": method, "reason": why, "candidate_triplets": int(len(cand)),
        "collinear_fraction": frac, "median_angle_cos": float(np.median(cos)),
        "median_epipole_ratio": float(np.median(ratio)), "baseline_spread_deg": spread, "one_line": bool(one_line),
        "thresholds": {"angle_cos": options.angle_cos_threshold, "epipole_ratio": options.epipole_threshold,
                       "baseline_spread_deg": limit},
    }


def normalisers(graph: ViewGraph, calibrated: bool) -> np.ndarray:
    """Pixels -> normalised coordinates per image: K^-1 when calibrated, Hartley otherwise."""
    if calibrated:
        return np.linalg.inv(graph.K)
    return hartley_normalisers(graph.keypoints, graph.sizes)


def measured_blocks(graph: ViewGraph, N: np.ndarray, calibrated: bool) -> PairBlocks:
    if calibrated:
        return PairBlocks(graph.n_images, graph.pairs, unit_frobenius(graph.E))
    return normalise_blocks(PairBlocks(graph.n_images, graph.pairs, graph.F), N)


def _pair_corr(graph: ViewGraph, N: np.ndarray, options: SolverOptions, seed: int):
    owner, xi, xj = pair_correspondences(graph, np.arange(len(graph.pairs)), options.max_pair_matches, seed)
    i, j = graph.pairs[owner, 0], graph.pairs[owner, 1]
    return owner, normalised_points(N, i, xi), normalised_points(N, j, xj)


def _normalised(tracks: Tracks, obs: np.ndarray, N: np.ndarray) -> list[np.ndarray]:
    return [normalised_points(N, tracks.image[obs[:, k]], tracks.xy[obs[:, k]]) for k in range(3)]


def _triplet_corr(tracks: Tracks, triplets: np.ndarray, N: np.ndarray, options: SolverOptions, seed: int):
    owner, obs = triplet_correspondences(tracks, triplets, options.max_triplet_matches, seed)
    return owner, obs, _normalised(tracks, obs, N)


def virtual_camera_matches(graph: ViewGraph, tracks: Tracks, triplets: np.ndarray,
                           options: SolverOptions = SolverOptions(), seed: int = 0):
    """The 3-view match that would define each triplet's virtual camera, and the candidates it was chosen from.

    Returns owner (k,) and obs (k, 3), the candidates as from
    `triplet_correspondences`, and best (m,) the chosen one's index into
    them per triplet (-1: none usable). One rule for VC and for the triplet
    inspector, which shows it for any triplet.
    """
    tri = np.sort(np.asarray(triplets, int).reshape(-1, 3), axis=1)
    owner, obs = triplet_correspondences(tracks, tri, options.max_triplet_matches, seed)
    tp = PairBlocks(graph.n_images, graph.pairs, graph.F).triplet_pair_index(tri)
    xs_px = np.stack([tracks.xy[obs[:, k]] for k in range(3)], 1)
    best = choose_matches(owner, xs_px, graph.F, tp, triplet_epipoles(graph.F, tp), graph.sizes[tri], len(tri))
    return owner, obs, best


def add_virtual_cameras(graph: ViewGraph, tracks: Tracks, cover: TripletCover, calibrated: bool,
                        options: SolverOptions = SolverOptions(), seed: int = 0) -> VirtualCameras | None:
    """One virtual camera per collinear triplet of the cover that has a usable 3-view match."""
    anchor = np.flatnonzero(cover.kept & cover.collinear)
    if len(anchor) == 0:
        return None
    N = normalisers(graph, calibrated)
    tri = cover.triplets[anchor]
    owner, obs, best = virtual_camera_matches(graph, tracks, tri, options, seed)
    xs = _normalised(tracks, obs, N)
    ok = best >= 0
    if not ok.any():
        return None
    sel = best[ok]
    xs_norm = np.stack([xs[k][sel] for k in range(3)], 1)
    blocks = measured_blocks(graph, N, calibrated)
    keep_tri = np.flatnonzero(ok)
    remap = -np.ones(len(tri), int)
    remap[keep_tri] = np.arange(len(keep_tri))
    in_kept = remap[owner] >= 0
    tri_corr = (remap[owner[in_kept]], xs[0][in_kept], xs[1][in_kept], xs[2][in_kept])
    pair_corr = _pair_corr(graph, N, options, seed) if calibrated else None
    return build_virtual_cameras(graph.n_images, anchor[ok], tri[ok], obs[sel], xs_norm, blocks, calibrated,
                                 pair_corr=pair_corr, tri_corr=tri_corr)


def average_tensors(graph: ViewGraph, cover: TripletCover, virtual: VirtualCameras | None,
                    options: SolverOptions = SolverOptions(), progress=None, cancel=None) -> Averaged:
    """Normalise, enrich with virtual cameras, and run the ADMM of the cover's method."""
    method = METHODS[cover.method]
    calibrated = calibrated_path(graph, method.name)
    N = normalisers(graph, calibrated)
    real = measured_blocks(graph, N, calibrated)
    kept = cover.kept
    tri = cover.triplets[kept]
    col = cover.collinear[kept]
    setting = method.averaging(calibrated)
    if method.rank4:
        triplets, collinear, recover = tri, np.ones(len(tri), bool), np.ones(len(tri), bool)
    else:
        if method.virtual_cameras:
            # collinear triplets are averaged with their virtual cameras and then recovered like
            # R4's: the position along their line comes from all their 3-view matches, which is
            # far steadier than the single match behind their virtual camera
            triplets, collinear, recover = tri, col.copy(), np.ones(len(tri), bool)
        else:
            triplets, collinear, recover = tri, np.zeros(len(tri), bool), np.ones(len(tri), bool)
    n_total = graph.n_images
    blocks = real
    averaged = np.ones(len(triplets), bool)
    if method.virtual_cameras and virtual is not None and virtual.n:
        n_total = graph.n_images + virtual.n
        blocks = PairBlocks(n_total, np.concatenate([real.pairs, virtual.pairs]), np.concatenate([real.blocks, virtual.blocks]))
        if not averages_collinear_triplets(options, calibrated):
            averaged = ~(collinear & triplets_in(np.sort(triplets, axis=1), virtual.triplet, n_total))
        vt = virtual.triplets()
        triplets = np.concatenate([triplets, vt])
        collinear = np.concatenate([collinear, np.zeros(len(vt), bool)])
        recover = np.concatenate([recover, np.ones(len(vt), bool)])
        averaged = np.concatenate([averaged, np.ones(len(vt), bool)])
    if len(triplets) == 0:
        raise ReconstructionError(f"the {method.name} cover is empty: no usable triplet of images")
    res = average(blocks, triplets[averaged], setting, options.averaging, progress=progress, cancel=cancel,
                  collinear=collinear[averaged])
    if not res.converged and not (cancel is not None and cancel()):
        log.warning("the %s averaging stopped at its cap of %d iterations without converging (primal %.1e, dual "
                    "%.1e, tolerance %.0e): the averaged tensors may still be moving", setting, res.iterations,
                    res.primal[-1], res.dual[-1], options.averaging.tolerance)
    return Averaged(setting, calibrated, N, blocks, np.sort(triplets, axis=1), collinear, recover, res, virtual, averaged)


def recover_models(graph: ViewGraph, tracks: Tracks, avg: Averaged, options: SolverOptions = SolverOptions(),
                   seed: int = 0, min_cameras: int = 3, timings: dict | None = None, progress=None, cancel=None) -> list[Model]:
    """Cameras per triplet, stitched per connected component, then triangulated: one Model each.

    `timings`, if given, receives the seconds spent in triplet recovery and in stitching.
    `progress(fraction, message)` hears of each phase; `cancel()` is checked between them.
    """
    import time

    def phase(fraction: float, message: str):
        if cancel is not None and cancel():
            raise Cancelled("cancelled")
        if progress is not None:
            progress(fraction, message)

    t0 = time.perf_counter()
    use = np.flatnonzero(avg.recover)
    tri, col = avg.triplets[use], avg.collinear[use]
    n = graph.n_images
    N = avg.N
    real_tri = np.all(tri < n, axis=1)
    phase(0.0, f"3-view matches of {len(tri)} triplets")
    owner, obs, xs = _triplet_corr(tracks, np.where(real_tri[:, None], tri, 0), N, options, seed)
    keep = real_tri[owner]
    tri_corr = (owner[keep], xs[0][keep], xs[1][keep], xs[2][keep])
    Y = avg.result.Y
    pair_rotations = None
    if avg.calibrated:
        owner_p, xi, xj = _pair_corr(graph, N, options, seed)  # real pairs come first in Y
        measured_R = None
        if options.refine != "none":
            pair_rotations, measured_R = _measured_rotations(graph, owner_p, xi, xj, options.cover.min_inliers)
            if avg.rank4:
                # R4's blocks are forced to collinear geometry, and with their own rotations a triplet
                # that is not collinear fails to recover and drops out: with measured ones it looked
                # sound (the mixed scene: 18 of 20 cameras registered, 7 m off, against the collinear
                # run's 12 within 11 mm)
                measured_R = None
        priors = None
        v = avg.virtual
        if v is not None and len(Y.pairs) > len(graph.pairs):
            P = len(Y.pairs)
            hp = np.zeros(P, bool)
            hp[len(graph.pairs):] = True
            pR = np.repeat(np.eye(3)[None], P, 0)
            pt = np.zeros((P, 3))
            pR[len(graph.pairs):] = v.prior_R
            pt[len(graph.pairs):] = v.prior_t
            priors = (hp, pR, pt)
        phase(0.1, f"cameras of {len(tri)} triplets")
        tc = recover_euclidean(Y, tri, col, (owner_p, xi, xj), tri_corr, priors, measured_R)
    else:
        phase(0.1, f"cameras of {len(tri)} triplets")
        tc = recover_projective(Y, tri, col, tri_corr)
    t1 = time.perf_counter()
    phase(0.6, "stitching the triplets into one frame")
    rotations = None
    if pair_rotations is not None:
        def rotations(ids, R):
            return _averaged_rotations(ids, R, *pair_rotations)
    quality = np.where(_untied_triplets(graph, tracks, tc.triplets), np.inf, tc.quality)
    parts = stitch(tc.triplets, Y.n, quality, P=tc.P, R=tc.R, C=tc.C, min_cameras=1, rotations=rotations)
    if timings is not None:
        timings["recovery"] = t1 - t0
        timings["stitching"] = time.perf_counter() - t1
    models = []
    for k, part in enumerate(parts):
        real = part.cameras < n
        if real.sum() < min_cameras:
            continue
        phase(0.8 + 0.2 * k / len(parts), f"triangulating the points of model {len(models) + 1}")
        shapes = (tc.triplets[part.triplets], tc.C[part.triplets]) if avg.calibrated and options.refine == "tracks" else None
        models.append(_model_from_part(graph, tracks, avg, part, real, shapes))
    return models


def _untied_triplets(graph: ViewGraph, tracks: Tracks, triplets: np.ndarray) -> np.ndarray:
    """The triplets (sorted, virtual nodes too) whose images shared points do not tie together (`tied_groups`).

    A triplet recovered from its tensors alone can join cameras that no
    point ties: bundle adjustment and the centre re-solve cannot hold such
    groups together (their normal equations are singular), and a collinear
    triplet without 3-view matches gives a scale of nothing. Left out of
    stitching, such triplets let the groups come out as separate models;
    the images tied to no other are named.
    """
    n = graph.n_images
    label = tied_groups(tracks, n)
    real = triplets < n
    lab = np.where(real, label[np.where(real, triplets, 0)], -2)  # virtual nodes: no say
    first = lab[np.arange(len(lab)), np.argmax(real, axis=1)]
    untied = np.any(real & ((lab != first[:, None]) | (lab < 0)), axis=1)
    if untied.any():
        covered = np.unique(triplets[real])
        loose = covered[label[covered] < 0]
        log.warning("%d triplet(s) join images that shared points do not tie (fewer than %d per pair along any "
                    "chain): they are not stitched, and groups of images that only they joined come out as "
                    "separate models%s", int(untied.sum()), MIN_SHARED_POINTS,
                    (f"; {len(loose)} image(s) share that many with no other and are left out: "
                     + ", ".join(graph.names[i] for i in loose)) if len(loose) else "")
    return untied


def _model_from_part(graph: ViewGraph, tracks: Tracks, avg: Averaged, part: Stitched, real: np.ndarray,
                     triplet_shapes: tuple[np.ndarray, np.ndarray] | None = None) -> Model:
    """One stitched component as a Model.

    With `triplet_shapes` (the stitched triplets and their own centres), its
    centres are also re-solved from all tracks, and a re-solve that keeps the
    triplets' shapes replaces the stitched centres when it reprojects better.
    """
    n = graph.n_images
    ids = part.cameras[real]
    registered = np.zeros(n, bool)
    registered[ids] = True
    P = np.full((n, 3, 4), np.nan)
    K = R = C = None
    if avg.calibrated:
        K = graph.K.copy()
        R = np.full((n, 3, 3), np.nan)
        C = np.full((n, 3), np.nan)
        R[ids], C[ids] = part.R[real], part.C[real]
        P[ids] = projection_from_pose(K[ids], R[ids], C[ids])
    else:
        P[ids] = np.linalg.inv(avg.N[ids]) @ part.P[real]
    t = tracks.restrict_images(registered, min_length=2)
    t, X = _triangulated(P, t, registered, avg.N)
    source = "stitched"  # which step gave the kept cameras: the stitched triplets, or a re-solve of their centres
    shape_change = {}  # per re-solve: how far it changed the triplets' shapes (refused beyond SHAPE_FACTOR)
    if triplet_shapes is not None and len(ids) >= 3 and t.n_tracks:
        # from the stitched centres, and from BATA rounds (for a stitched model far off): of those that
        # keep the triplets' shapes, the one whose tracks reproject best wins, the stitched model included
        # (only the best so far is kept: at 2000 cameras each candidate's tracks take hundreds of MiB)
        best = (_fit(P, t, X), C[ids], P, t, X, "stitched")
        all_tracks = tracks.restrict_images(registered, min_length=2)
        for from_bearings in (False, True):
            C_new = _centres_from_tracks(K, R, C, ids, t, X, from_bearings)
            if C_new is None:
                continue
            if not avg.rank4:
                change = triplet_shape_change(*triplet_shapes, ids, C_new)
                shape_change["bata rounds" if from_bearings else "tracks"] = change
                if not change <= SHAPE_FACTOR:
                    continue
            P_new = P.copy()
            P_new[ids] = projection_from_pose(K[ids], R[ids], C_new)
            t_new, X_new = _triangulated(P_new, all_tracks, registered, avg.N)
            fit = _fit(P_new, t_new, X_new)
            if fit < best[0]:
                best = (fit, C_new, P_new, t_new, X_new, "bata rounds" if from_bearings else "tracks")
            del t_new, X_new
        del all_tracks
        _, C[ids], P, t, X, source = best
    info = {"triplets_stitched": int(len(part.triplets)), "tree_depth": int(part.depth.max()) if len(part.depth) else 0,
            "cameras_from": source, "resolve_shape_change": shape_change}
    if avg.virtual is not None:
        virt = part.cameras[~real]
        if avg.calibrated:
            info["virtual_centres"] = part.C[~real].tolist()
        info["virtual_nodes"] = virt.tolist()
    colors = graph.track_colors(t)
    model = Model(list(graph.names), graph.sizes.copy(), registered, P, X, t, K=K, R=R, C=C, colors=colors,
                  metric=avg.calibrated, info=info)
    # before BA the cameras are only approximate: keep generous thresholds, BA tightens them
    return clean(model, max_error_px=max(8.0, 3.0 * float(np.median(observation_errors(model, X)))) if len(X) else 8.0)


SHAPE_FACTOR = 3.0


def triplet_shape_change(triplets: np.ndarray, local_C: np.ndarray, ids: np.ndarray, C_new: np.ndarray) -> float:
    """How far re-solved centres change their triplets' shapes: the largest, over cameras, of a camera's
    median triplet's change of a baseline ratio (a factor, 1 = unchanged; inf where none can be measured).

    A re-solve is kept only within SHAPE_FACTOR.

    A triplet's shape (the ratios of its three baselines) is what its own
    recovery measures well, and no drift of scale along a chain changes it.
    The angle cost of the re-solve cannot see cameras clump: on a 500-camera
    KITTI trajectory it pulled the 50 cameras of a curve onto one point and
    still reprojected better. Such cameras' triplets change shape manyfold,
    so a re-solve is refused when any camera's median triplet changes a
    baseline ratio by more than 3x. The reference is the triplets and not
    the stitched model, whose misplaced cameras a good re-solve moves
    (2000 KITTI cameras: 28.6 m to 2.1 m, refused by a check against the
    stitched baselines). Not for R4 (the caller's choice): the shapes of
    its rank-4 triplets are not to be trusted (with the check, R4 on 45
    KITTI cameras stayed 3.0 m off instead of 5 mm, and on the mixed scene
    5.5 m instead of 11 mm). The bound of 3 was set on those KITTI 06 and 00 trajectories; on windows of
    KITTI 00 and 07 and on Herz-Jesu (`linea benchmark defaults`, 3 seeds) the sound re-solves changed their
    triplets' shapes by at most 1.044 (median 1.016), far inside it.
    """
    pos, placed = _positions_in(ids, triplets)  # virtual nodes are not in ids
    pos, local_C = pos[placed], local_C[placed]
    a, b = np.array([0, 1, 0]), np.array([1, 2, 2])
    old = np.linalg.norm(local_C[:, a] - local_C[:, b], axis=2)
    new = np.linalg.norm(C_new[pos[:, a]] - C_new[pos[:, b]], axis=2)
    sound = np.all(old > 0, axis=1)
    if not sound.any() or not new.max() > 0:
        return float("inf")
    new = np.maximum(new, 1e-9 * new.max())  # two centres that now coincide: a billionfold change
    change = np.ptp(np.log(new[sound] / old[sound]), axis=1)
    cams = pos[sound].ravel()
    per_camera = group_median(cams, np.repeat(change, 3)[:, None], np.unique(cams))
    return float(np.exp(np.max(per_camera)))


def _positions_in(ids: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of node ids `rows` (k, m) in sorted `ids`, and which rows have all their nodes there."""
    pos = np.searchsorted(ids, rows)
    return pos, np.all(ids[np.minimum(pos, len(ids) - 1)] == rows, axis=1)


def _fit(P: np.ndarray, t: Tracks, X: np.ndarray) -> float:
    """Median reprojection error of the tracks, an observation behind its camera counting as the worst.

    Without the cheirality term a chain that collapsed and turned inside out in the centre solve
    (which measures angles between lines, not rays) can look better than the right one.
    """
    err = pixel_errors(P, t, X)
    err[depths(P, np.c_[X, np.ones(len(X))], t.image, t.track) <= 0] = np.inf
    return float(np.median(err)) if len(err) else np.inf


def _triangulated(P: np.ndarray, t: Tracks, registered: np.ndarray, N: np.ndarray) -> tuple[Tracks, np.ndarray]:
    """The tracks that triangulate to finite points, and those points."""
    X = to_euclidean(triangulate(P, t, registered, N)[0])
    good = np.all(np.isfinite(X), axis=1)
    return t.select(good), X[good]


def _measured_rotations(graph: ViewGraph, owner, xi, xj, min_inliers: int):
    """R_ij = R_i R_j^T of every verified pair, from its own essential matrix and cheirality.

    Returns (i, j, R_ij) of the strong pairs, for rotation averaging, and R_ij of
    every pair in graph order, NaN for the weak ones, for the triplets.
    """
    R, _, _ = relative_poses(unit_frobenius(graph.E), owner, xi, xj)
    strong = graph.n_inliers >= min_inliers
    per_pair = np.where(strong[:, None, None], R, np.nan)
    return (graph.pairs[strong, 0], graph.pairs[strong, 1], R[strong]), per_pair


def _averaged_rotations(ids: np.ndarray, R: np.ndarray, i: np.ndarray, j: np.ndarray, R_ij: np.ndarray) -> np.ndarray:
    """Rotations of the nodes `ids` (sorted; virtual ones too), averaged over the image pairs among them, from R."""
    pos, both = _positions_in(ids, np.c_[i, j])
    return average_rotations(R, pos[both, 0], pos[both, 1], R_ij[both])[0]


# The re-solve's camera system couples every two cameras of a track, so its cost grows with the square
# of the tracks' lengths: on a 2000-camera KITTI trajectory, once the tracks of inconsistent components were
# kept (71 views each on average), it ran past 20 minutes. Ten views spread along each track keep its span.
RESOLVE_VIEWS_PER_TRACK = 10


def _centres_from_tracks(K, R, C, ids: np.ndarray, t: Tracks, X: np.ndarray,
                         bearing_start: bool = False) -> np.ndarray | None:
    """The registered cameras' centres re-solved from all tracks (RESOLVE_VIEWS_PER_TRACK views of each), rotations fixed.

    None when the solve breaks down numerically (a singular system: a camera
    the tracks hardly reach); the stitched centres then stand.
    """
    local = -np.ones(len(K), int)
    local[ids] = np.arange(len(ids))
    t_local = Tracks(t.track, local[t.image], t.keypoint, t.xy, t.n_tracks).thinned(RESOLVE_VIEWS_PER_TRACK)
    try:
        C_new = refine_positions(R[ids], C[ids], K[ids], t_local, X, bearing_start=bearing_start)[0]
    except (RuntimeError, np.linalg.LinAlgError) as e:  # SuperLU: "Factor is exactly singular"
        log.warning("the centre re-solve from the tracks failed (%s): the stitched centres stand", e)
        return None
    return C_new if np.all(np.isfinite(C_new)) else None
