"""The peers, run on the very same COLMAP database as Linea: GLOMAP, COLMAP incremental and Theia.

Each runs in a child process with a time limit, so that a crash or a hang
of a peer becomes a row marked failed, not the end of the benchmark. The
child times the peer itself (wall time of the mapping call only).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PEERS = ("glomap", "colmap", "theia")
LABELS = {"glomap": "GLOMAP", "colmap": "COLMAP incremental", "theia": "Theia"}


@dataclass
class PeerResult:
    """A peer's largest model, in Linea's image order."""

    name: str
    registered: np.ndarray  # (n,) bool
    R: np.ndarray  # (n, 3, 3) camera from world, NaN where not registered
    C: np.ndarray  # (n, 3)
    focal: np.ndarray  # (n,) pixels
    mean_reprojection_error_px: float
    seconds: float
    n_models: int
    error: str | None = None
    n_points: int = 0
    n_observations: int = 0


def _empty(peer: str, n: int, error: str | None, seconds: float = float("nan")) -> PeerResult:
    return PeerResult(peer, np.zeros(n, bool), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan),
                      np.full(n, np.nan), float("nan"), seconds, 0, error)


def _child(peer: str, db: str | None, images: str, names: list[str], queue, seed: int, refine_intrinsics: bool):
    try:
        run = _theia if peer == "theia" else _colmap_mapper
        queue.put(run(peer, db, images, names, seed, refine_intrinsics))
    except Exception as e:  # the peer failed: say so in its row
        queue.put(_empty(peer, len(names), f"{type(e).__name__}: {e}"))


def _colmap_mapper(peer: str, db: str | None, images: str, names: list[str], seed: int,
                   refine_intrinsics: bool) -> PeerResult:
    """GLOMAP or COLMAP incremental through pycolmap; its mapping call is timed."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    out = tempfile.mkdtemp(prefix=f"linea-{peer}-")
    t0 = time.perf_counter()
    if db is None:  # end to end: the peer's own features and matches, with its defaults
        db = str(Path(out) / "database.db")
        pycolmap.extract_features(db, images, image_names=names)
        pycolmap.match_exhaustive(db)
    if peer == "glomap":
        opt = pycolmap.GlobalPipelineOptions()
        opt.random_seed = seed
        ba = opt.mapper.bundle_adjustment
        ba.refine_focal_length = ba.refine_extra_params = refine_intrinsics
        recs = pycolmap.global_mapping(db, images, out, opt)
    else:
        opt = pycolmap.IncrementalPipelineOptions()
        opt.random_seed = seed
        opt.ba_refine_focal_length = opt.ba_refine_extra_params = refine_intrinsics
        recs = pycolmap.incremental_mapping(db, images, out, opt)
    seconds = time.perf_counter() - t0
    n = len(names)
    index = {nm: i for i, nm in enumerate(names)}
    res = _empty(peer, n, None, seconds)
    res.n_models = len(recs)
    if recs:
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        for img in rec.images.values():
            if not img.has_pose or img.name not in index:
                continue
            i = index[img.name]
            pose = img.cam_from_world()
            res.R[i] = pose.rotation.matrix()
            res.C[i] = -res.R[i].T @ np.asarray(pose.translation)
            res.focal[i] = float(np.mean(img.camera.focal_length_x if hasattr(img.camera, "focal_length_x")
                                         else img.camera.params[0]))
            res.registered[i] = True
        rec.update_point_3d_errors()
        res.mean_reprojection_error_px = float(rec.compute_mean_reprojection_error())
        res.n_points, res.n_observations = rec.num_points3D(), rec.compute_num_observations()
    return res


def _theia(peer: str, db: str | None, images: str, names: list[str], seed: int, refine_intrinsics: bool) -> PeerResult:
    """Theia's global SfM (pytheia) on the database's verified matches, with Theia's default options.

    Theia needs a relative pose per pair where the database stores E or F,
    so its own two-view estimator runs on each pair's stored inliers, and its
    track builder joins them. The timed span covers that, the tracks and the
    reconstruction; reading the database (Linea's reader, in Python) is left
    out. Cameras with a trusted focal length are held fixed unless
    `refine_intrinsics`; others start without one and Theia calibrates them
    (focal length only, so that the reprojection error is a pinhole's).
    Theia seeds its RANSAC itself: `seed` cannot reach it.
    """
    if db is None:
        raise ValueError("Theia runs on a database's matches here, not end to end on images")
    os.environ.setdefault("GLOG_minloglevel", "2")  # this child's own log: Theia's glog chatter off
    try:
        import pytheia as pt
    except ImportError:
        raise RuntimeError("pytheia is not installed (pip install -e '.[bench]')") from None
    from ..io.colmap_db import read_database

    c = read_database(db)
    if sorted(names) != sorted(c.names):
        raise ValueError("the database's images are not the benchmark's")
    threads = os.cpu_count() or 1
    t0 = time.perf_counter()
    recon, priors, ids = _theia_views(pt, c)
    graph, builder = pt.sfm.ViewGraph(), pt.sfm.TrackBuilder(2, 10_000)  # every track of two views or more
    pt.sfm.BulkAddViewGraphEdgesAndCorrespondences(graph, builder, *_theia_edges(pt, c, priors, ids, threads))
    builder.BuildTracks(recon)
    opt = pt.sfm.ReconstructionEstimatorOptions()
    opt.num_threads = threads
    fixed = bool(c.prior_focal.all()) and not refine_intrinsics
    opt.intrinsics_to_optimize = pt.sfm.OptimizeIntrinsicsType.NONE if fixed else pt.sfm.OptimizeIntrinsicsType.FOCAL_LENGTH
    summary = pt.sfm.GlobalReconstructionEstimator(opt).Estimate(graph, recon)
    seconds = time.perf_counter() - t0
    if not summary.success:
        return _empty(peer, len(names), f"Theia: {summary.message.strip()}", seconds)
    return _theia_result(peer, recon, dict(zip(c.names, ids)), names, seconds)


def _theia_views(pt, c):
    """A Theia reconstruction with one view per image, its intrinsics prior set where the focal length is trusted."""
    recon, priors, ids = pt.sfm.Reconstruction(), [], []
    for i, nm in enumerate(c.names):
        ids.append(recon.AddView(nm, 0, float(i)))
        p = pt.sfm.CameraIntrinsicsPrior()
        p.image_width, p.image_height = int(c.sizes[i][0]), int(c.sizes[i][1])
        p.camera_intrinsics_model_type = "PINHOLE"
        if c.prior_focal[i]:
            K = c.K[i]
            p.focal_length.value = [float(K[0, 0])]
            p.aspect_ratio.value = [float(K[1, 1] / K[0, 0])]
            p.principal_point.value = [float(K[0, 2]), float(K[1, 2])]
            p.skew.value = [0.0]
        recon.MutableView(ids[-1]).SetCameraIntrinsicsPrior(p)
        priors.append(p)
    pt.sfm.SetCameraIntrinsicsFromPriors(recon)
    return recon, priors, ids


def _theia_edges(pt, c, priors, ids, threads: int):
    """Theia's two-view estimates on each stored pair's inliers, in bulk per pair of distinct cameras.

    Returns the view-graph edges and their inlier points as
    BulkAddViewGraphEdgesAndCorrespondences takes them.
    """
    camera = [(c.prior_focal[i], *c.sizes[i], *c.K[i].ravel()) for i in range(len(c.names))]
    groups = {}
    for (a, b), (m, *_) in sorted(c.geometries.items()):
        groups.setdefault((camera[a], camera[b]), []).append((a, b, m))
    first, second, infos, pts_i, pts_j = [], [], [], [], []
    for pairs in groups.values():
        xa = [c.keypoints[a][m[:, 0]] for a, _, m in pairs]
        xb = [c.keypoints[b][m[:, 1]] for _, b, m in pairs]
        offsets = np.r_[0, np.cumsum([len(x) for x in xa])].astype(np.uint64)
        a0, b0, _ = pairs[0]
        out = pt.sfm.BulkEstimateTwoViewInfo(offsets, np.concatenate(xa).astype(np.float32),
                                             np.concatenate(xb).astype(np.float32), priors[a0], priors[b0],
                                             pt.sfm.EstimateTwoViewInfoOptions(), threads)
        for k, (a, b, _) in enumerate(pairs):
            inliers = out["inlier_indices"][out["inlier_offsets"][k]:out["inlier_offsets"][k + 1]]
            if not out["success"][k] or len(inliers) == 0:
                continue
            info = pt.sfm.TwoViewInfo()
            info.rotation_2, info.position_2 = out["orientations"][k], out["positions"][k]
            info.num_verified_matches = len(inliers)
            first.append(ids[a])
            second.append(ids[b])
            infos.append(info)
            pts_i.append(xa[k][inliers].astype(float))
            pts_j.append(xb[k][inliers].astype(float))
    return first, second, infos, pts_i, pts_j


def _theia_result(peer: str, recon, view_of: dict, names: list[str], seconds: float) -> PeerResult:
    """The estimated views in the benchmark's image order, and the mean reprojection error of the estimated tracks."""
    res = _empty(peer, len(names), None, seconds)
    res.n_models = 1
    P = {}
    for i, nm in enumerate(names):
        view = recon.View(view_of[nm])
        if not view.IsEstimated():
            continue
        cam = view.Camera()
        res.R[i], res.C[i] = cam.GetOrientationAsRotationMatrix(), cam.GetPosition()
        res.focal[i] = cam.FocalLength()
        res.registered[i] = True
        P[view_of[nm]] = cam.GetCalibrationMatrix() @ res.R[i] @ np.c_[np.eye(3), -res.C[i]]
    errors = []
    for tid in recon.TrackIds():
        track = recon.Track(tid)
        if not track.IsEstimated():
            continue
        res.n_points += 1
        for vid in track.ViewIds():
            if vid in P:
                y = P[vid] @ track.Point()
                errors.append(np.linalg.norm(y[:2] / y[2] - recon.View(vid).GetFeature(tid).point))
    res.n_observations = len(errors)
    res.mean_reprojection_error_px = float(np.mean(errors)) if errors else float("nan")
    return res


def run_peer(peer: str, database: Path | None, images: Path | None, names: list[str], timeout_s: float = 600.0,
             seed: int = 0, refine_intrinsics: bool = True) -> PeerResult:
    """Run GLOMAP (`glomap`), COLMAP incremental (`colmap`) or Theia (`theia`, on a database only) on `database`.

    `refine_intrinsics=False` holds the database's cameras fixed in the peer's bundle adjustment, as Linea
    holds a calibration file's: comparisons on calibrated input then treat intrinsics alike.

    `images` may be an empty folder for synthetic scenes: the peers only read
    pixels for point colours. Without a database the peer runs end to end on
    the images `names` in `images`: its own features and exhaustive matching.
    """
    if peer not in PEERS:
        raise ValueError(f"unknown peer {peer!r}")
    if images is None:
        images = Path(tempfile.mkdtemp(prefix="linea-noimages-"))
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(peer, None if database is None else str(database), str(images),
                                               list(names), q, seed, refine_intrinsics))
    p.start()
    res, deadline = None, time.monotonic() + timeout_s
    while res is None and time.monotonic() < deadline:
        try:
            res = q.get(timeout=1.0)
        except queue.Empty:
            if not p.is_alive():  # died (a crash) without a result: no point in waiting on
                try:
                    res = q.get(timeout=1.0)
                except queue.Empty:
                    break
    p.join(5)
    if p.is_alive():
        p.terminate()
        p.join()
    if res is None:
        n = len(names)
        reason = f"no result within {timeout_s:.0f} s" if p.exitcode in (None, 0, -15) else f"crashed (exit code {p.exitcode})"
        res = PeerResult(peer, np.zeros(n, bool), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan),
                         np.full(n, np.nan), float("nan"), float("nan"), 0, reason)
    return res
