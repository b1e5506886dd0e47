"""Euclidean bundle adjustment with pycolmap (Ceres), on the Model's own tracks.

Robust loss in pixels (Cauchy by default: it keeps refining through the
outlier matches that averaging tolerates). The focal length can be refined,
shared by all images or per image, for self-calibrated runs; the principal
point stays fixed unless asked, since it is poorly constrained.
`pycolmap.bundle_adjustment` fixes the gauge itself and takes a
cancellation token, which a watcher thread trips when `cancel()` says so
(Ceres releases the GIL, so the watcher runs).

Cameras and points are solved jointly on at most the views of each track
that MAX_COUPLING allows; the points are then refined alone on all views.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from ..errors import Cancelled, ReconstructionError
from ..io.colmap_model import from_pycolmap, to_pycolmap
from ..model import Model
from ..tracks import largest_view_cap

LOSSES = ("cauchy", "huber", "soft_l1", "trivial")

# Ceres solves BA's reduced camera system directly (sparse Schur, CHOLMOD) up to this many images, and
# iteratively (preconditioned CG) beyond. pycolmap switches at 1000 images, and past it the iterations grow
# with a sequence's length: on a synthetic KITTI trajectory of 2000 cameras, 20 points each, the iterative
# solver had not converged after 19 minutes where the direct one took 268 s (110 s at 1000 cameras). The
# direct solver stays within memory while even a dense reduced matrix (6 parameters per camera, 8 bytes each)
# fits in SCHUR_MEMORY_BYTES; the fill-in of a real one is far below that.
SCHUR_MEMORY_BYTES = 2 * 1024 ** 3
MAX_DIRECT_SOLVER_IMAGES = int(np.sqrt(SCHUR_MEMORY_BYTES / 8.0) // 6)  # 2730

# Ceres stops when an iteration lowers the cost by less than this fraction. With the intrinsics held, at
# its own default, 1e-6 (GLOMAP's global BA uses 1e-5): poses and points have converged there (KITTI 06,
# calibrated: the same positions to 5 decimals as at 1e-8, in half the time). A focal length being
# refined can lie in a flat valley (short forward motion), where the cost falls by little per iteration
# long before f has converged: on KITTI 06's ten 5-frame sub-sequences, self-calibrated, 1e-6 left f up
# to 8 % away from where 1e-8 and 1e-10 agree (590 against 638 px). Solving again at 1e-6 until f
# stopped moving did not help (each solve moved it by less than 1e-4), nor did a first round at 1e-6
# and a second at 1e-8 (590 px again). So refining intrinsics keeps 1e-8 in every round.
FUNCTION_TOLERANCE = 1e-6
FUNCTION_TOLERANCE_INTRINSICS = 1e-8

# Ceres's inner iterations: after each Levenberg-Marquardt step, each point (and, where they are free, each
# camera) is refined alone, which follows the curved valley between depth and position that the linearised
# step cuts across. Measured on the models the first BA round starts from (one-off scripts on
# `bundle_adjust`, the same start both ways): on two synthetic 300-frame KITTI windows, calibrated, 9 + 5
# iterations became 5 + 2 and the time fell by 22 and 30 % at the same positions (0.0031 and 0.0036 m); on
# the track files, self-calibrated, Golden Statue's first round took 4.1 s against 8.6 s, Drinking Fountain's
# 0.36 against 1.02 s, at the same focal length to 0.1 px. End to end (`linea benchmark tracks`) every
# reprojection error is the same to 3 decimals; on real KITTI 06 sub-sequences the same positions to 4
# decimals, BA 0.05 s slower on 5 frames and 39 % faster on 20.
INNER_ITERATIONS = True


# An observation couples its camera, through its point, with every other view of the track: the Schur
# complement that Ceres forms each iteration costs the sum of the squared track lengths, not the number of
# observations. So the joint solve keeps the views of each track to at most K, for the largest K whose
# observation-weighted mean track length sum(min(k, K)^2) / sum(min(k, K)) is at most MAX_COUPLING; the
# solve then costs at most MAX_COUPLING camera pairs per observation, linear in the observations. The views
# kept are spread along the track, its ends included, so that it still ties its span; the points are then
# refined alone on all their views (cameras held: nothing couples, the cost is linear). The bound sits above
# the 300- and 500-frame KITTI windows of the benchmarks (40 and 45), which stay exact; a 2000-frame KITTI
# trajectory that returns to its streets has 95 (tracks of up to 202 views) and 36 s per iteration exactly.
MAX_COUPLING = 50


def joint_views_per_track(lengths: np.ndarray, max_coupling: float = MAX_COUPLING) -> int | None:
    """The largest views-per-track cap that keeps the joint solve's coupling within `max_coupling`; None when
    the tracks already do."""
    return largest_view_cap(lengths, lambda c: float((c ** 2).sum() / max(c.sum(), 1)) <= max_coupling)


def _run_cancellable(solve, token, cancel) -> None:
    """Run Ceres on a worker thread so that the caller stays able to stop it.

    The calling thread polls `cancel()` every 0.1 s and, being in Python
    rather than inside one long C++ call, also receives Ctrl-C at once; both
    cancel the token, which Ceres checks between iterations.
    """
    failure: list[BaseException] = []

    def work():
        try:
            solve()
        except BaseException as e:  # re-raised in the caller's thread
            failure.append(e)

    worker = threading.Thread(target=work, name="bundle-adjustment", daemon=True)
    worker.start()
    try:
        while worker.is_alive():
            worker.join(0.1)
            if cancel is not None and cancel():
                token.cancel()
    except KeyboardInterrupt:
        token.cancel()
        worker.join()
        raise
    if token.is_cancelled or (failure and isinstance(failure[0], InterruptedError)):
        raise Cancelled("bundle adjustment cancelled by the user")
    if failure:
        raise failure[0]


def shares_intrinsics(model: Model) -> bool:
    """Every registered image has the same K (then one camera, and one focal length, serves them all)."""
    reg = np.flatnonzero(model.registered)
    return model.K is None or len(reg) == 0 or bool(np.allclose(model.K[reg], model.K[reg[0]], rtol=1e-9, atol=1e-9))


def bundle_adjust(model: Model, refine_focal: bool = False, shared_focal: bool | None = None,
                  loss: str = "cauchy", loss_scale_px: float = 1.0, max_iterations: int = 100,
                  refine_principal_point: bool = False, radial: bool = False, num_threads: int = -1,
                  max_coupling: float = MAX_COUPLING, cancel=None) -> Model:
    """The refined copy of a metric `model`: K (if asked), R, C, P and points.

    `shared_focal` (default: when every registered image has the same K)
    refines one focal length for all images, else one per image. `radial`
    refines a lens's radial term too (COLMAP's SIMPLE_RADIAL: one focal
    length, square pixels, one k), starting from the model's own or 0: a
    real lens's distortion would otherwise pull the focal length away from
    the truth. The joint solve sees as many views of each track as
    `max_coupling` allows (see MAX_COUPLING). `cancel()` is polled every
    0.1 s while Ceres runs and stops it (raising Cancelled).
    `info["bundle_adjustment"]` records the errors before and after.
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}")
    reg = np.flatnonzero(model.registered)
    if len(reg) < 2:
        raise ReconstructionError("bundle adjustment needs at least two registered cameras")
    if shared_focal is None:
        shared_focal = shares_intrinsics(model)
    if radial and model.info.get("radial") is None:
        model = replace(model, info=dict(model.info, radial=np.zeros(model.n_images)))
    t = model.tracks.observations(model.registered[model.tracks.image])
    cap = joint_views_per_track(t.lengths, max_coupling)
    joint = cap is None  # every view in one solve
    rec = to_pycolmap(model if joint else replace(model, tracks=t.thinned(cap)), shared_camera=shared_focal)
    if rec.num_points3D() == 0:
        raise ReconstructionError("bundle adjustment needs points seen by two registered cameras")

    intrinsics = refine_focal or refine_principal_point or radial
    options = _options(loss, loss_scale_px, max_iterations, num_threads,
                       FUNCTION_TOLERANCE_INTRINSICS if intrinsics else FUNCTION_TOLERANCE)
    options.refine_focal_length = bool(refine_focal)
    options.refine_principal_point = bool(refine_principal_point)
    options.refine_extra_params = bool(radial)

    before = model.mean_reprojection_error()
    _solve(rec, options, cancel)
    out = from_pycolmap(rec, model)  # every track's observations, undistorted again with the refined lens
    if not joint:  # the points on all their views, the cameras held
        del rec
        out = _refine_points(out, shared_focal, _options(loss, loss_scale_px, max_iterations, num_threads,
                                                         FUNCTION_TOLERANCE), cancel)
    after = out.mean_reprojection_error()
    if not np.isfinite(after):
        raise ReconstructionError("bundle adjustment diverged")
    out.info["bundle_adjustment"] = {
        "mean_reprojection_error_px_before": before, "mean_reprojection_error_px_after": after,
        "loss": loss, "loss_scale_px": loss_scale_px,
        "refine_focal": bool(refine_focal), "shared_focal": bool(shared_focal), "radial": bool(radial),
        "joint_views_per_track": cap,
    }
    return out


# With the cameras held, each point is a problem of its own, so the points are refined in parts of at most
# this many observations. A 2000-camera KITTI trajectory has 9.7 million, and splitting them into parts of
# 2 million lowered the run's peak by 991 MiB (`linea benchmark scale`), about 130 bytes per observation.
POINTS_PER_SOLVE_OBSERVATIONS = 2_000_000


def _refine_points(model: Model, shared_focal: bool, options, cancel) -> Model:
    """`model` with its points refined on all their views, the cameras held, POINTS_PER_SOLVE_OBSERVATIONS
    observations at a time (whole tracks)."""
    options.refine_rig_from_world = False
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    views = np.bincount(model.tracks.track, minlength=model.tracks.n_tracks)
    part = np.cumsum(views) // POINTS_PER_SOLVE_OBSERVATIONS  # consecutive tracks, whole
    points = model.points.copy()
    for k in np.unique(part):
        mine = part == k
        sub = replace(model, points=model.points[mine], tracks=model.tracks.select(mine),
                      colors=None if model.colors is None else model.colors[mine])
        rec = to_pycolmap(sub, shared_camera=shared_focal)
        _solve(rec, options, cancel)
        points[mine] = from_pycolmap(rec, sub).points
        del rec
    return replace(model, points=points)


def _options(loss: str, loss_scale_px: float, max_iterations: int, num_threads: int, function_tolerance: float):
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss.upper())
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    options.ceres.solver_options.num_threads = int(num_threads)
    options.ceres.solver_options.function_tolerance = function_tolerance
    options.ceres.solver_options.use_inner_iterations = INNER_ITERATIONS
    options.ceres.max_num_images_direct_sparse_cpu_solver = MAX_DIRECT_SOLVER_IMAGES
    return options


def _solve(rec, options, cancel) -> None:
    import pycolmap

    token = pycolmap.CancellationToken()
    _run_cancellable(lambda: pycolmap.bundle_adjustment(rec, options, token), token, cancel)
