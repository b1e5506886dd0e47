"""Self-calibration of an uncalibrated input on a few windows of it, then the calibrated pipeline.

Why: the metric upgrade of one projective reconstruction of hundreds of
cameras does not hold (at 1000 frames of KITTI 06 the focal length came out
twice the truth and the model 114 m off; at 250 straight frames 27 % and
67 m). Projective drift along the chain leaves no single plane at infinity,
and the projective BA of such a chain crawls. The self-calibration
constraints are local, so they are solved where they hold: on windows
(`graph.windows`) run through the uncalibrated pipeline as they are, the
paper's fundamental-matrix averaging included. Their focal lengths and
principal points are combined, weighted by how well each window pins its
focal length down (a near-critical window, a straight stretch, has a flat
focal profile and counts little). With that K every pair's F becomes an
essential matrix, and the whole input runs calibrated, K a prior that bundle
adjustment refines, as it refines an EXIF focal length.

Only inputs whose images all have one size take this path (one camera: a
video, a sequence): a shared K is what carries over from a window to the rest.
A short input (LONG_INPUT images or fewer) is one window, all of it: the
pipeline's `auto` self-calibrates an image set so, and then reconstructs it
with that K, because the calibrated pipeline holds more of a hard set
together (README, "Self-calibrated, then calibrated").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .errors import ReconstructionError
from .graph.windows import calibration_windows
from .io.calibration import K_from_focal
from .parallel import run_in_processes
from .refine.selfcalib import SelfCalibOptions
from .viewgraph import ViewGraph

log = logging.getLogger(__name__)

# images per window: the largest uncalibrated reconstruction measured to upgrade well in one piece is the
# paper's Sphinx (70 cameras); KITTI sub-sequences of 5 to 20 frames self-calibrate within 6 %
WINDOW_SIZE = 60
MAX_WINDOWS = 5  # a median over five survives two windows that fail or mislead (it gates the weighted mean)
LONG_INPUT = 2 * WINDOW_SIZE  # longer inputs are calibrated on windows; shorter ones in one piece
# a window's focal std (relative) when its self-calibration ran no focal profile (the motion was not
# near-critical, so the algebraic upgrade fixed f): a judgement, since a window's real error also carries
# its lens and its drift
FOCAL_STD_UNPROFILED = 0.02
# no window's std counts as less than this: the median focal error that refine/selfcalib.py measured on
# noisy random layouts after its Euclidean refinement was 0.16 %, before it 0.49 %
FOCAL_STD_FLOOR = 0.005
GATE_SIGMAS = 3.0  # a window's focal length this many of its stds from the others' is left out as failed
# a window counts as failed when it registers less than half its images, or when its principal point is
# further from the image centre than 5 times the self-calibration's prior on it (2 % of the long side,
# refine/selfcalib.SelfCalibOptions.principal_point_sigma): such a model fits the data but not a camera
MIN_REGISTERED = 0.5
MAX_PRINCIPAL_OFFSET = 5 * SelfCalibOptions().principal_point_sigma


@dataclass
class WindowResult:
    """One window's self-calibration."""

    images: list[str]
    registered: int
    focal_px: float = float("nan")
    principal_point: tuple[float, float] = (float("nan"), float("nan"))
    focal_std_rel: float = float("nan")
    error: str | None = None  # why the window made no model

    def as_dict(self) -> dict:
        return {"first": self.images[0], "last": self.images[-1], "images": len(self.images),
                "registered": self.registered, "focal_px": self.focal_px,
                "principal_point": list(self.principal_point), "focal_std_rel": self.focal_std_rel,
                "error": self.error}


def one_camera(graph: ViewGraph) -> bool:
    """An uncalibrated input whose images all have one size: one K can serve them all."""
    return not graph.calibrated and len(np.unique(graph.sizes, axis=0)) == 1


def needs_windows(graph: ViewGraph) -> bool:
    """An uncalibrated input of one image size, too long to self-calibrate in one piece."""
    return one_camera(graph) and graph.n_images > LONG_INPUT


def _middle(f: np.ndarray, std: np.ndarray) -> float:
    """The median window's focal length, one vote per window (of an even count, the surer of the middle two)."""
    order = np.lexsort((std, f))  # by focal length, ties by std
    lower, upper = order[(len(f) - 1) // 2], order[len(f) // 2]
    return float(f[lower] if std[lower] <= std[upper] else f[upper])


def combine(windows: list[WindowResult]) -> tuple[float, np.ndarray, float, np.ndarray]:
    """(focal, principal point offset from the image centre, the focal length's relative std, which windows
    count) over the windows that made a model. Raises ReconstructionError when none did.

    Each window's focal length is an estimate with its own std (the profile's curvature; FOCAL_STD_UNPROFILED
    where there was none): those within GATE_SIGMAS of their stds from the median window are averaged with
    weights 1 / std^2, the maximum-likelihood combination of independent estimates. The median alone would
    throw the other windows' information away: on a straight stretch of KITTI two windows at +3.8 % (std
    2.5 %) and -1.2 % (std 1.3 %) average to -0.1 %. The median itself gives each window one vote, not its
    weight: a window's std is its own claim, and a broken window can be sure of itself. On the 1000-camera
    scale scene one window, 16 of whose 60 cameras were left out, claimed 0.1 % at +9 %; by weight it was
    the median, and it left out the three windows at -0.3 %, +1.1 % and +1.5 %.
    """
    made = np.array([w.error is None and np.isfinite(w.focal_px) and w.focal_px > 0
                     and bool(np.all(np.isfinite(w.principal_point))) for w in windows], bool)
    if not made.any():
        raise ReconstructionError("self-calibration failed on every window of the sequence: "
                                  + "; ".join(w.error or "no focal length" for w in windows)
                                  + " (give --focal or --calibration)")
    f = np.array([w.focal_px for w in windows])
    pp = np.array([w.principal_point for w in windows], float)
    std = np.maximum([w.focal_std_rel if np.isfinite(w.focal_std_rel) else FOCAL_STD_UNPROFILED for w in windows],
                     FOCAL_STD_FLOOR)
    weight = np.where(made, 1.0 / std ** 2, 0.0)
    middle = _middle(f[made], std[made])
    used = made & (np.abs(f / middle - 1.0) <= GATE_SIGMAS * std)  # the median window among them
    w = weight[used]  # a failed window's focal length may be NaN: only the used ones enter the sums
    focal = float(w @ f[used] / w.sum())
    centre = w @ pp[used] / w.sum()
    return focal, centre, float(1.0 / np.sqrt(w.sum())), used


def principal_point_spread(windows: list[WindowResult], used: np.ndarray) -> list[float]:
    """The std (px, in x and in y) of the used windows' principal points, NaN with fewer than two.

    Why the report gives it: bundle adjustment holds the principal point, since a sequence's images pin it
    down poorly, and a few pixels of it bend a long trajectory (4 px cost 0.30 m on 150 KITTI-like frames
    at the same reprojection error; README, "Scale and memory"). How far the windows disagree is the one
    measure of that error the run has.
    """
    pp = np.array([w.principal_point for w in windows], float)[used]
    return np.std(pp, axis=0, ddof=1).tolist() if len(pp) > 1 else [float("nan")] * 2


def _window_result(images: list[str], models, size: np.ndarray) -> WindowResult:
    """The largest model's focal length, principal point offset and focal std; an error when it fails the
    checks of MIN_REGISTERED and MAX_PRINCIPAL_OFFSET, or its focal profile has no minimum (a critical
    motion: a straight road seen without a turn fits every focal length)."""
    m = max(models, key=lambda m: m.n_registered)
    K = m.K[m.registered]
    up = m.info.get("metric_upgrade") or {}
    std = up.get("focal_std_rel")
    offset = (float(np.median(K[:, 0, 2] - (size[0] - 1) / 2)), float(np.median(K[:, 1, 2] - (size[1] - 1) / 2)))
    r = WindowResult(images, int(m.n_registered), float(np.median(0.5 * (K[:, 0, 0] + K[:, 1, 1]))), offset,
                     float(std) if std is not None else float("nan"))
    if r.registered < MIN_REGISTERED * len(images):
        r.error = f"registered {r.registered} of its {len(images)} images"
    elif up.get("focal_at_bound") or r.focal_std_rel == np.inf:
        r.error = "has no focal length: its focal profile has no minimum inside the searched range"
    elif np.hypot(*offset) > MAX_PRINCIPAL_OFFSET * size.max():
        r.error = f"has its principal point {np.hypot(*offset):.0f} px from the image centre"
    return r


def _window_job(reconstruct: Callable, graph: ViewGraph, names: list[str], report) -> WindowResult:
    """One window in its own process: its reconstruction, reduced to what the combination needs."""
    try:
        models = reconstruct(graph, report)
    except ReconstructionError as e:  # one window that fails is reported, not the end of the run
        return WindowResult(names, 0, error=str(e))
    return _window_result(names, models, graph.sizes[0])


def calibrate_on_windows(graph: ViewGraph, reconstruct: Callable, threads: int = 1, progress=None,
                         cancel=None) -> tuple[np.ndarray, dict]:
    """K (n, 3, 3) for every image from the self-calibration of windows of `graph`, and what the windows gave
    (for the report: the combined focal length, its std, the principal point and its spread over the windows,
    and each window's result).

    reconstruct(window_graph, report) -> models: the uncalibrated pipeline on one window (a subgraph), with
    report(fraction, message) its progress; it must pickle (a module-level function, or a partial of one),
    since each window runs in a process of its own, `threads` at once (`parallel.run_in_processes`: the
    windows are independent, and Cancel stops them at once). progress(fraction, message) reports over all
    windows.
    """
    if needs_windows(graph):
        windows = calibration_windows(graph, WINDOW_SIZE, min(MAX_WINDOWS, max(1, graph.n_images // WINDOW_SIZE)))
    else:  # a short input is one window: all of it
        windows = [np.arange(graph.n_images)]
    if not windows:
        raise ReconstructionError(f"no connected group of {WINDOW_SIZE} images to self-calibrate on")
    names = [[graph.names[i] for i in images] for images in windows]
    what = [f"window {k + 1} of {len(windows)} ({w[0]} .. {w[-1]})" for k, w in enumerate(names)]
    done = np.zeros(len(windows))

    def on_progress(k: int, fraction: float, message: str) -> None:
        done[k] = fraction
        if progress is not None:
            progress(float(done.mean()), f"{what[k]}: {message}" if message else what[k])

    if progress is not None:
        progress(0.0, f"{len(windows)} window{'s' * (len(windows) > 1)} of {max(len(w) for w in windows)} images, "
                      f"{min(max(threads, 1), len(windows))} at a time")
    jobs = [(reconstruct, graph.subgraph(images), w) for images, w in zip(windows, names)]
    results = run_in_processes(_window_job, jobs, threads, cancel, on_progress, what="a calibration window",
                               labels=[f"self-calibration, {w}" for w in what])
    for w, r in zip(what, results):
        if r.error is not None:
            log.warning("self-calibration, %s: left out, it %s", w, r.error if r.registered else f"failed: {r.error}")
        else:
            log.info("self-calibration, %s: %d cameras, focal %.1f px (std %.3g)", w, r.registered, r.focal_px,
                     r.focal_std_rel)
    focal, offset, std, used = combine(results)
    K = K_from_focal(focal, graph.sizes)  # the principal point at the centre, then the windows' offset from it
    K[:, :2, 2] += offset
    return K, {"focal_px": focal, "principal_point_offset_px": offset.tolist(), "focal_std_rel": std,
               "principal_point_spread_px": principal_point_spread(results, used),
               "window_size": max(len(w) for w in windows),
               "windows": [w.as_dict() for w in results], "windows_used": int(used.sum())}


def essential_from_fundamental(F: np.ndarray, Ki: np.ndarray, Kj: np.ndarray) -> np.ndarray:
    """The nearest essential matrices (unit Frobenius norm) to Ki^T F Kj, batched (P, 3, 3)."""
    U, _, Vt = np.linalg.svd(np.swapaxes(Ki, 1, 2) @ F @ Kj)
    E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
    return E / np.linalg.norm(E, axis=(1, 2), keepdims=True)


def with_intrinsics(graph: ViewGraph, K: np.ndarray, info: dict) -> ViewGraph:
    """The graph made calibrated by K: each pair's E from its F; the inliers stay those of F."""
    i, j = graph.pairs.T
    E = essential_from_fundamental(graph.F, K[i], K[j])
    return replace(graph, K=K, E=E, info=dict(graph.info, windowed_calibration=info))
