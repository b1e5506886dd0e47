"""The staged pipeline: input -> features -> matching -> calibration -> cover -> averaging -> recovery -> BA.

One function per stage, with typed inputs and outputs, a progress callback
`progress(stage, fraction, message)` and a cancel flag `cancel() -> bool`
checked between (and, where it can be, inside) stages. `STAGE_TABLE` lists
them with what each makes and depends on; `run` walks it and times each
stage, for the command line, the GUI's worker thread and the benchmarks
alike, so a rerun after changing a cover option can skip the front end.
"""

from __future__ import annotations

import logging
import shutil
import sqlite3
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .averaging.admm import AveragingOptions, AveragingResult
from .averaging.virtual import VirtualCameras
from .batched import set_threads
from .errors import Cancelled, InputError, ReconstructionError
from .frontend.database import read_database
from .frontend.features import FeatureOptions
from .frontend.matching import MatchOptions
from .frontend.run import FrontendOptions, extract_and_match
from .geometry import projection_from_pose
from .graph.baseline import drop_pairs, no_baseline_pairs
from .graph.cover import CoverOptions, TripletCover, build_cover
from .io.calibration import K_from_focal, read_calibration
from .io.colmap_db import read_only_uri
from .io.exif import intrinsics_from_exif
from .io.images import list_images, natural_key
from .io.output import (atomic_output_dir, build_report, write_cameras_json, write_points, write_report,
                        write_sparse_models)
from .io.tracks_mat import read_tracks_mat
from .methods import AUTO, METHODS
from .model import Model
from .nview import PairBlocks
from .progress import Progress, StageEvent, for_stage
from .recovery.triangulate import to_euclidean, triangulate
from .refine.euclidean import bundle_adjust, shares_intrinsics
from .refine.filtering import (MAX_PAIR_DISAGREEMENT_DEG, MIN_MODEL_CAMERAS, MISFIT_FACTOR, MISFIT_MIN_PX,
                               abnormal_cameras, all_observation_errors, cameras_against_pairs, clean, drop_weak_cameras,
                               min_observations, misfit_cameras, unregister)
from .refine.projective import ProjectiveBAOptions, projective_bundle_adjust
from .refine.resection import register_remaining
from .refine.selfcalib import metric_upgrade
from .solver import (Averaged, SolverOptions, add_virtual_cameras, average_tensors, builds_virtual_cameras,
                     calibrated_path, choose_method, recover_models)
from .tracks import Tracks, build_tracks
from .viewgraph import ViewGraph
from .windowed_calibration import calibrate_on_windows, needs_windows, one_camera, with_intrinsics

log = logging.getLogger(__name__)

STAGES = ("features", "matching", "calibration", "cover", "averaging", "recovery", "bundle_adjustment")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


INTRINSICS_SOURCES = ("auto", "file", "focal", "none")


@dataclass(frozen=True)
class Intrinsics:
    """Where the camera intrinsics come from: one choice, so two sources can never both be set.

    auto: a calibration file beside the images, else EXIF, else none (a
    database's own cameras); file: a calibration file (KITTI calib.txt, a
    3x3 K.txt, COLMAP cameras.txt/.bin); focal: one focal length in pixels,
    principal point at the image centre; none: uncalibrated, self-calibrated
    at the end.
    """

    source: str = "auto"  # one of INTRINSICS_SOURCES
    file: str | None = None  # source "file" only
    focal: float | None = None  # source "focal" only, pixels

    def __post_init__(self):
        if self.source not in INTRINSICS_SOURCES:
            raise InputError(f"unknown intrinsics source {self.source!r}: one of {', '.join(INTRINSICS_SOURCES)}")
        if (self.file is not None) != (self.source == "file"):
            raise InputError("a calibration file goes with the intrinsics source 'file', and that source needs one")
        if self.source == "focal":
            if self.focal is None or not np.isfinite(self.focal) or self.focal <= 0:
                raise InputError(f"--focal must be a positive number of pixels, got {self.focal}")
        elif self.focal is not None:
            raise InputError("a focal length goes with the intrinsics source 'focal' only")

    @classmethod
    def from_flags(cls, calibration=None, focal=None, uncalibrated: bool = False) -> Intrinsics:
        """From the command line's --calibration FILE, --focal PX and --uncalibrated, of which at most one."""
        if (calibration is not None) + (focal is not None) + bool(uncalibrated) > 1:
            raise InputError("give at most one of --calibration, --focal and --uncalibrated")
        if calibration is not None:
            return cls("file", file=str(calibration))
        if focal is not None:
            return cls("focal", focal=float(focal))
        return cls("none") if uncalibrated else cls()


@dataclass(frozen=True)
class PipelineOptions:
    """Everything `linea reconstruct` can be told. Defaults are the documented ones."""

    method: str = AUTO  # or a name of methods.METHODS
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    # bundle adjustment's focal length for calibrated input: "auto" refines a prior (EXIF, --focal, a
    # database's prior) and keeps a calibration file's; "on" refines any, "off" keeps any. A
    # self-calibrated focal length is always refined.
    refine_focal: str = "auto"
    frontend: FrontendOptions = field(default_factory=FrontendOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    bundle_adjustment: bool = True
    # after the first BA round, images that no triplet placed are registered from the model's points
    # (refine.resection)
    resection: bool = True
    seed: int = 0


@dataclass
class Inputs:
    """What the input stage read: the viewing graph, tracks, and where things came from."""

    kind: str  # images | database | tracks (| window: a calibration window; | synthetic: a benchmark's scene)
    path: Path
    graph: ViewGraph
    tracks: Tracks
    calibration_source: str
    images_dir: Path | None = None
    focal_prior: bool = False  # K is a prior to refine (EXIF, --focal, a database's prior), not a calibration
    # K came from the calibration stage's windows: the input itself is uncalibrated (uncalibrated() gives it)
    windowed: bool = False

    def uncalibrated(self) -> Inputs:
        """The input as it was read, before the calibration stage gave it a K."""
        if not self.windowed:
            return self
        info = dict(self.graph.info)
        before = info.pop("windowed_calibration")["calibration_source"]
        return replace(self, graph=replace(self.graph, K=None, E=None, info=info), calibration_source=before,
                       focal_prior=False, windowed=False)


@dataclass
class Result:
    """A finished run: every stage's output, kept for the report, the export and the GUI."""

    inputs: Inputs
    method: str | None  # None for the stages a run stopped before (`run`'s stop_after)
    decision: dict | None
    cover: TripletCover | None
    averaged: Averaged | None
    models_before_ba: list[Model]
    models: list[Model]
    timings: dict
    options: PipelineOptions
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        # refinement leaves out a model that is no reconstruction: pair each model with its own before BA
        if len(self.models_before_ba) != len(self.models):
            self.models_before_ba = [self.models_before_ba[m.info["part"]] for m in self.models]

    @property
    def calibrated(self) -> bool:
        return self.averaged.calibrated

    def reprojection(self, models: list[Model]) -> dict:
        """The reprojection error of `models` over all the input's observations of their registered images, and
        what their cleaning removed (`refine.filtering.all_observation_errors`)."""
        parts = [all_observation_errors(m, self.inputs.tracks) for m in models]
        e = np.concatenate([p.errors for p in parts]) if parts else np.zeros(0)
        inl = np.concatenate([p.inlier_errors for p in parts]) if parts else np.zeros(0)
        return {"mean_px": float(e.mean()) if len(e) else float("nan"),
                "median_px": float(np.median(e)) if len(e) else float("nan"), "observations": int(len(e)),
                "inliers": int(len(inl)), "inlier_mean_px": float(inl.mean()) if len(inl) else float("nan"),
                "points": int(sum(len(m.points) for m in models)),
                "observations_removed": int(sum(p.observations_removed for p in parts)),
                "points_removed": int(sum(p.points_removed for p in parts)),
                "unprojectable": int(sum(p.unprojectable for p in parts))}

    def report(self) -> dict:
        g = self.inputs.graph
        n_reg = int(registered_images(self.models, g.n_images).sum())  # an image in two models counts once
        after, before = self.reprojection(self.models), self.reprojection(self.models_before_ba)
        v = self.averaged.virtual
        extra = {
            "input": {"kind": self.inputs.kind, "path": str(self.inputs.path)},
            "calibration_source": self.inputs.calibration_source,
            "windowed_calibration": g.info.get("windowed_calibration"),
            "method_decision": self.decision,
            "averaging": {"setting": self.averaged.method, "iterations": self.averaged.result.iterations,
                          "converged": self.averaged.result.converged,
                          "essential_constraints": self.averaged.result.essential_constraints,
                          "triplets_averaged": int(self.averaged.averaged.sum()),
                          # collinear triplets recovered and stitched, their pairs averaged through their virtual cameras
                          "triplets_recovered_only": int((~self.averaged.averaged).sum())},
            "models": [{"n_registered": m.n_registered, "n_points": int(len(m.points)),
                        "mean_reprojection_error_px": m.mean_reprojection_error(),
                        "projective_ba_error_px": m.info.get("projective_ba", {}).get("mean_error_px"),
                        "cameras_from": m.info.get("cameras_from"),
                        "resolve_shape_change": m.info.get("resolve_shape_change"),
                        "resected": [m.names[i] for i in m.info.get("resected", [])],
                        "anchored": [m.names[i] for i in m.info.get("anchored", [])],
                        **_focal_info(m)}
                       for m in self.models],
            "unregistered": [g.names[i] for i in np.flatnonzero(~registered_images(self.models, g.n_images))],
            "n_pairs": int(len(g.pairs)), "pairs": _pair_counts(g), "n_tracks": int(self.inputs.tracks.n_tracks),
            "bundle_adjustment": self.options.bundle_adjustment, "seed": self.options.seed,
            "refine": self.options.solver.refine if self.calibrated else None,
            "virtual_cameras": self.options.solver.virtual_cameras,
            "virtual_cameras_enabled": (METHODS[self.method].virtual_cameras
                                        and builds_virtual_cameras(self.options.solver, self.calibrated)),
            "notes": self.notes,
            # EVALUATION.md's error counts every observation of the registered cameras; the inliers' stands beside
            "reprojection": {"all_observations": {"mean_px": after["mean_px"], "median_px": after["median_px"],
                                                  "observations": after["observations"],
                                                  "unprojectable": after["unprojectable"]},
                             "inliers": {"mean_px": after["inlier_mean_px"],
                                         "mean_px_before_ba": before["inlier_mean_px"],
                                         "observations": after["inliers"], "points": after["points"]},
                             "removed": {"observations": after["observations_removed"],
                                         "points": after["points_removed"]}},
        }
        tri = dict(self.cover.summary(), virtual_cameras=0 if v is None else int(v.n))
        return build_report(self.method, self.calibrated, g.n_images, n_reg, after["mean_px"], before["mean_px"],
                            self.timings, tri, version=__version__, **extra)


# The dataclasses a Result is made of: all that a saved result (`core.io.archive`) may name.
RESULT_TYPES = (Result, Inputs, PipelineOptions, Intrinsics, FrontendOptions, FeatureOptions, MatchOptions, SolverOptions,
                CoverOptions, AveragingOptions, ViewGraph, Tracks, TripletCover, Averaged, PairBlocks,
                AveragingResult, VirtualCameras, Model)


def _mean_error(models: list[Model]) -> float:
    e = [m.reprojection_errors() for m in models]
    e = np.concatenate(e) if e else np.zeros(0)
    return float(e.mean()) if len(e) else float("nan")


def _pair_counts(g: ViewGraph) -> dict:
    """Image pairs tried, verified (a two-view model with enough inliers), and left out unverified or without a baseline."""
    no_baseline = len(g.info.get("no_baseline_pairs", []))
    verified = int(len(g.pairs)) + no_baseline
    tried = int(g.info.get("n_pairs_tried", verified))
    return {"tried": tried, "verified": verified, "not_verified": tried - verified, "no_baseline": no_baseline,
            "used": int(len(g.pairs))}


def registered_images(models, n: int) -> np.ndarray:
    """(n,) whether some model registered each image (an image in two models counts once)."""
    r = np.zeros(n, bool)
    for m in models:
        r |= m.registered
    return r


def _focal_info(m: Model) -> dict:
    if m.K is None or not m.metric:
        return {}
    if not m.registered.any():
        return {}
    out = {"focal_px_median": _median_focal(m)}
    if m.info.get("focal"):  # a metric input's focal length: its prior, and whether BA refined it
        out.update(focal_prior_px=m.info["focal"]["prior_px"], focal_refined_in_ba=m.info["focal"]["refined_in_ba"],
                   lens="SIMPLE_RADIAL" if "radial_k" in m.info["focal"] else "PINHOLE")
        if "radial_k" in m.info["focal"]:
            out["radial_k"] = m.info["focal"]["radial_k"]
    return out


def _check(cancel):
    if cancel is not None and cancel():
        raise Cancelled("cancelled")


# ---------------------------------------------------------------------------
# stage 1: input (images -> features + matching; or a database; or a track file)


def input_kind(path: Path) -> str:
    if path.is_dir():
        return "images"
    suffix = path.suffix.lower()
    if suffix == ".db":
        return "database"
    if suffix == ".mat":
        return "tracks"
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    raise InputError(f"{path}: not an image folder, a COLMAP database (.db) or a track file (.mat)")


CALIBRATION_FILES = ("calib.txt", "K.txt", "cameras.txt", "cameras.bin")
REFINE_FOCAL = ("auto", "on", "off")
# a prior focal length that bundle adjustment moves by more than this is reported. A judgement, not a
# measurement: an EXIF focal length converted from the lens and sensor is usually a few per cent off
FOCAL_PRIOR_CHANGE = 0.10


def resolve_intrinsics(options: PipelineOptions, names, paths, sizes) -> tuple[np.ndarray | None, str, bool]:
    """K per image, where it came from (file, focal, a calibration file beside the images, EXIF, or none), and
    whether it is a prior that bundle adjustment refines (EXIF, --focal) rather than a calibration."""
    n = len(names)
    if options.refine_focal not in REFINE_FOCAL:
        raise InputError(f"--refine-focal must be one of {', '.join(REFINE_FOCAL)}, not {options.refine_focal!r}")
    given = options.intrinsics
    if given.source == "none":
        return None, "none (--uncalibrated)", False
    if given.source == "file":
        return read_calibration(given.file, n, sizes), f"file {given.file}", False
    if given.source == "focal":
        return K_from_focal(given.focal, sizes), f"--focal {given.focal:g} px", True
    if paths is not None:
        folder = Path(paths[0]).parent
        for name in CALIBRATION_FILES:  # a calibration shipped with the images, as KITTI does
            if (folder / name).is_file():
                return (read_calibration(folder / name, n, sizes), f"file {folder / name} (found beside the images)",
                        False)
        K = intrinsics_from_exif(paths, sizes)
        if K is not None:
            return K, "EXIF focal length", True
    return None, "none found (no --calibration, --focal or EXIF): uncalibrated", False


def load_input(path: str | Path, options: PipelineOptions = PipelineOptions(), progress: Progress | None = None,
               cancel=None, cache: str | Path | None = None) -> Inputs:
    """Read the input and build its viewing graph and tracks (features and matching for images)."""
    path = Path(path)
    kind = input_kind(path)
    if kind == "images":
        images = list_images(path)
        K, source, prior = resolve_intrinsics(options, images.names, images.paths, images.sizes)
        _check(cancel)
        graph = extract_and_match(images, K, options.frontend, progress=progress, cancel=cancel, cache=cache)
        images_dir = path
    elif kind == "database":
        K, prior = None, False
        source = "COLMAP database cameras"
        if options.intrinsics.source != "auto":
            names, sizes = _database_images(path)
            K, source, prior = resolve_intrinsics(options, names, None, sizes)
        graph = read_database(path, K=K, calibrated=False if options.intrinsics.source == "none" else None,
                              threads=options.frontend.threads, progress=for_stage(progress, "matching"),
                              cancel=cancel)
        if graph.calibrated and K is None:
            source, prior = "COLMAP database cameras (prior focal lengths)", True
        elif not graph.calibrated and K is None:
            source = "none (the database cameras carry no trusted focal length): uncalibrated"
        images_dir = None
    else:
        graph, tracks = read_tracks_mat(path)
        source = "none (track files are uncalibrated)"
        return Inputs(kind, path, graph, tracks, source)  # curated tracks: no baseline screening
    _check(cancel)
    if len(graph.pairs) == 0:
        raise ReconstructionError(f"{path}: no image pair could be matched and verified (no overlap?)")
    step = for_stage(progress, "matching")  # the matching stage's last steps, which have no fraction of their own
    if step is not None:
        step(1.0, "screening the pairs' baselines")
    graph = screen_baselines(graph, options.frontend.threshold_px)
    if step is not None:
        step(1.0, "building tracks")
    tracks = build_tracks(graph)
    return Inputs(kind, path, graph, tracks, source, images_dir, focal_prior=prior)


def screen_baselines(graph: ViewGraph, threshold_px: float = 1.0) -> ViewGraph:
    """Drop pairs without a baseline (pure rotation, a camera standing still); refuse when all are."""
    bad, why = no_baseline_pairs(graph, threshold_px)
    graph.info["no_baseline_pairs"] = [[graph.names[i], graph.names[j]] for i, j in graph.pairs[bad]]
    graph.info["baseline_measure"] = why["measure"]
    if bad.all():
        raise ReconstructionError("the cameras did not move between any two images (pure rotation or a stationary "
                                  "camera): there is no baseline to reconstruct 3D structure from")
    if bad.any():
        log.warning("%d image pair(s) have no baseline (pure rotation or a camera standing still) and are left out",
                    int(bad.sum()))
        graph = drop_pairs(graph, bad)
    return graph


def _database_images(path: Path):
    """Names and sizes of a database's images, in Linea's (natural sort) order."""
    con = sqlite3.connect(read_only_uri(path), uri=True)
    try:
        rows = con.execute("SELECT images.name, cameras.width, cameras.height FROM images JOIN cameras "
                           "ON images.camera_id = cameras.camera_id").fetchall()
        rows.sort(key=lambda r: natural_key(r[0]))
        return [r[0] for r in rows], np.array([[r[1], r[2]] for r in rows], float)
    except (sqlite3.Error, ValueError, TypeError) as e:  # a damaged table may hold text or NULL anywhere
        raise InputError(f"{path}: not a COLMAP database ({e})") from None
    finally:
        con.close()


# ---------------------------------------------------------------------------
# stages 2-4: cover, averaging, recovery


def make_cover(graph: ViewGraph, options: PipelineOptions, progress=None) -> tuple[str, dict, TripletCover]:
    """Pick the method (auto) and build its triplet cover."""
    method = options.method
    decision = {"picked": method, "reason": "set by the user, not picked by auto"}
    if method == AUTO:
        method, decision = choose_method(graph, options.solver.cover, options.seed)
    calibrated_path(graph, method)  # fails early when gesfm has no calibration
    cover = build_cover(graph, method, options.solver.cover, progress=for_stage(progress, "cover"))
    cover.decision = decision
    if not cover.kept.any():
        raise ReconstructionError(f"the {method} triplet cover is empty: no usable triplet of images"
                                  + (" (every triplet is collinear: try --method vc or r4)"
                                     if METHODS[method].drops_collinear else ""))
    return method, decision, cover


def run_averaging(inputs: Inputs, cover: TripletCover, options: PipelineOptions, progress=None, cancel=None) -> Averaged:
    graph = inputs.graph
    virtual = None
    if METHODS[cover.method].virtual_cameras:
        calibrated = calibrated_path(graph, cover.method)
        if builds_virtual_cameras(options.solver, calibrated):
            virtual = add_virtual_cameras(graph, inputs.tracks, cover, calibrated, options.solver, options.seed)
    return average_tensors(graph, cover, virtual, options.solver, progress=for_stage(progress, "averaging"),
                           cancel=cancel)


def run_recovery(inputs: Inputs, averaged: Averaged, options: PipelineOptions, progress=None, cancel=None) -> list[Model]:
    models = recover_models(inputs.graph, inputs.tracks, averaged, options.solver, options.seed,
                            progress=for_stage(progress, "recovery"), cancel=cancel)
    if not models:
        raise ReconstructionError("no group of 3 or more cameras could be stitched together")
    for k, m in enumerate(models):  # what refinement needs to know: the calibration, and which part it is
        m.info["focal_prior"] = inputs.focal_prior
        m.info["self_calibrated"] = inputs.windowed
        m.info["part"] = k
    return models


# ---------------------------------------------------------------------------
# stage 5: refinement (BA; projective BA and metric upgrade when uncalibrated)


def refine(models: list[Model], options: PipelineOptions, progress=None, cancel=None,
           inputs: Inputs | None = None) -> tuple[list[Model], list[str]]:
    """Bundle-adjust each model. Projective models are refined, upgraded to metric, then refined again.

    With `inputs` (and `options.resection`), the images that a model's points can place are registered
    between the BA rounds (`refine.resection`). A model whose cameras are all in a larger one (that grew
    so) is left out. Then a camera that sees too few of its model's points is not registered, and a model left with
    fewer than three cameras is left out (`refine.filtering`); when none is left, ReconstructionError.
    """
    out, notes = [], []
    cameras = np.array([max(m.n_registered, 1) for m in models], float)
    ends = np.cumsum(cameras) / max(cameras.sum(), 1.0)  # a model's share of the stage: its cameras
    for k, m in enumerate(models):
        _check(cancel)
        lo, hi = (0.0 if k == 0 else ends[k - 1]), ends[k]
        at = lambda f: lo + (hi - lo) * f  # noqa: E731 - a fraction of this model's share
        name = f"model {k + 1} of {len(models)}"
        refine_focal = refines_focal(m, options)
        prior = _median_focal(m) if m.metric else None
        upgraded = 0.0 if m.metric else 0.5  # a projective model's metric upgrade, then the BA rounds
        if not m.metric:
            m = _upgrade(m, options, cancel, _span(progress, at(0.0), at(upgraded), f"{name}: metric upgrade"),
                         None if inputs is None else inputs.tracks)
            misfit = m.info["metric_upgrade"].get("misfit", [])
            if misfit:
                after = " after the projective bundle adjustment" if options.bundle_adjustment else ""
                notes.append(f"{name}: {len(misfit)} camera(s) do not fit their points{after} (median error over "
                             f"{MISFIT_FACTOR:g} times the model's and {MISFIT_MIN_PX:g} px) and are left out of the "
                             "self-calibration, for the resection to place again: " + ", ".join(misfit[:8])
                             + (" ..." if len(misfit) > 8 else ""))
                log.warning("%s", notes[-1])
            unplaced = m.info["metric_upgrade"]["unplaced"]
            if unplaced:
                notes.append(f"{name}: {unplaced} camera(s) are not registered: the self-calibration's plane at "
                             "infinity runs through their centres")
                log.warning("%s", notes[-1])
        held = registered_images(out, m.n_images)
        if held[m.registered].all():
            notes.append(f"{name} is left out: its cameras are all in a larger model")
            log.info("%s", notes[-1])
            continue
        def resect(m: Model, name: str = name) -> Model:
            return _resect(m, inputs, options, name) if inputs is not None and options.resection else m
        # a calibrated input's focal length refined: its lens's radial term with it (a self-calibrated
        # model keeps the pinhole of its upgrade)
        radial = refine_focal and prior is not None

        def adjust(m: Model, refine_focal: bool = refine_focal, radial: bool = radial) -> Model:
            """One BA round, then the observations off by more than 4 px dropped."""
            return clean(bundle_adjust(m, refine_focal=refine_focal, radial=radial, cancel=cancel), max_error_px=4.0,
                         retriangulate=False)
        if not options.bundle_adjustment:
            m = resect(m)
        else:
            # two rounds, as COLMAP does: BA, drop observations off by more than 4 px, BA again; the
            # second starts near the optimum and ends sooner (0.011 against 0.008 min on the sample)
            mid = upgraded + 0.6 * (1 - upgraded)
            _span(progress, at(upgraded), at(mid), f"{name}: bundle adjustment, round 1 of 2")
            m = resect(adjust(m))
            _span(progress, at(mid), at(1.0), f"{name}: bundle adjustment, round 2 of 2")
            m = adjust(m)
        abnormal = abnormal_cameras(m)
        if abnormal.any():
            f = np.median(0.5 * (m.K[abnormal, 0, 0] + m.K[abnormal, 1, 1]))
            notes.append(f"{name}: {int(abnormal.sum())} camera(s) have a focal length (median {f:.3g} px) or lens term "
                         "outside COLMAP's bounds (0.1 to 10 times the image's long side, |k| <= 1) and are not "
                         "registered" + ("" if m.info.get("focal") else ": the self-calibration failed"))
            log.warning("%s", notes[-1])
            m = unregister(m, abnormal)
            if m.n_registered < MIN_MODEL_CAMERAS:
                continue
        astray = np.zeros(m.n_images, bool) if inputs is None else \
            cameras_against_pairs(m, inputs.graph, options.solver.cover.min_inliers)
        if astray.any():
            notes.append(f"{name}: {int(astray.sum())} camera(s) disagree with their own image pairs' rotations by "
                         f"more than {MAX_PAIR_DISAGREEMENT_DEG:g} degrees and are not registered: "
                         + ", ".join(m.names[i] for i in np.flatnonzero(astray)))
            log.warning("%s", notes[-1])
            m = unregister(m, astray)
            if m.n_registered < MIN_MODEL_CAMERAS:
                continue
            if options.bundle_adjustment:  # the cameras left, without the pull of those that were astray
                m = adjust(m)
        need = min_observations(focal_per_camera=refine_focal and not shares_intrinsics(m))
        kept = drop_weak_cameras(m, need)
        _span(progress, at(1.0), at(1.0), f"{name}: done")
        if kept.n_registered < MIN_MODEL_CAMERAS:
            log.warning("%s is not a reconstruction: %d of its %d cameras see %d or more of its points", name,
                        kept.n_registered, m.n_registered, need)
            continue
        if kept.n_registered < m.n_registered:
            log.warning("%s: %d camera(s) see fewer than %d of its points and are not registered", name,
                        m.n_registered - kept.n_registered, need)
            m = clean(kept, max_error_px=4.0, retriangulate=not options.bundle_adjustment)
        if prior is not None and m.metric:  # a copy of info: without BA, m is still the model before BA
            focal = {"prior_px": prior, "final_px": _median_focal(m),
                     "refined_in_ba": bool(refine_focal and options.bundle_adjustment)}
            if m.info.get("radial") is not None:
                focal["radial_k"] = float(np.median(np.asarray(m.info["radial"])[m.registered]))
            m = replace(m, info=dict(m.info, focal=focal))
        note = focal_warning(m)
        if note:
            notes.append(note)
            log.warning(note)
        out.append(m)
    if not out:
        raise ReconstructionError("nothing was reconstructed: no model kept three cameras that each see enough of "
                                  "its points")
    return out, notes


def _resect(m: Model, inputs: Inputs, options: PipelineOptions, name: str) -> Model:
    """`m` with the images its points place (`refine.resection`), which its info lists under "resected" (and,
    those a verified pair placed, under "anchored")."""
    grown, added = register_remaining(m, inputs.graph, inputs.tracks, options.seed)
    if not added:
        return m
    on_pair = len(grown.info.get("anchored", [])) - len(m.info.get("anchored", []))
    log.info("%s: %d image(s) registered from the model's points%s: %s", name, len(added),
             f" ({on_pair} of them anchored on a verified pair)" if on_pair else "",
             ", ".join(m.names[i] for i in added[:8]) + (" ..." if len(added) > 8 else ""))
    return replace(grown, info=dict(grown.info, resected=list(m.info.get("resected", [])) + added))


def _span(progress, lo: float, hi: float, what: str):
    """A callback f -> bundle adjustment's progress lo + (hi - lo) f, for one step; it reports the step's start."""
    if progress is None:
        return None

    def say(f: float, message: str = "") -> None:
        progress("bundle_adjustment", lo + (hi - lo) * f, what + (f": {message}" if message else ""))
    say(0.0)
    return say


def _upgrade(m: Model, options: PipelineOptions, cancel, progress=None, input_tracks: Tracks | None = None) -> Model:
    """Projective BA (when enabled), then self-calibration to a Euclidean model.

    The metric cameras use the constrained pinhole intrinsics (zero skew,
    square pixels) that the Euclidean BA and COLMAP's PINHOLE model keep.
    When the motion leaves the focal length undetermined (forward motion
    with little rotation is close to a critical motion), the model says so
    in its info, and the report asks the user for a focal length. With `input_tracks`, the projective
    BA's error is also measured over all of them (the paper's figure, EVALUATION.md's count).
    """
    P, X = m.P, np.c_[m.points, np.ones(len(m.points))]
    projective_ba = {}
    if options.bundle_adjustment:
        r = projective_bundle_adjust(P, X, m.tracks, ProjectiveBAOptions(), cancel=cancel,
                                     progress=None if progress is None else lambda f, msg="": progress(0.6 * f, msg))
        P, X = r.P, r.X_h
        projective_ba = {"mean_error_px": float(r.mean_error_after), "mean_error_inliers_px": float(r.mean_error_inliers),
                         "mean_error_before_px": float(r.mean_error_before), "iterations": int(r.iterations)}
        if input_tracks is not None:
            projective = replace(m, P=P, points=to_euclidean(X))
            projective_ba["mean_error_all_observations_px"] = all_observation_errors(projective, input_tracks).mean
    # a camera that does not fit its points (the projective BA could not place it) would pull the plane at
    # infinity: it waits for the resection
    misfit = misfit_cameras(P, m.tracks, to_euclidean(X), m.registered)
    if np.count_nonzero(m.registered & ~misfit) < MIN_MODEL_CAMERAS:  # too few would be left: the upgrade decides
        misfit[:] = False
    P_up = np.where(misfit[:, None, None], np.nan, P)
    up = metric_upgrade(P_up, m.sizes, X, tracks=m.tracks, cancel=cancel, progress=None if progress is None else
                        lambda f, msg="": progress((0.6 if options.bundle_adjustment else 0.0) + 0.4 * f, msg))
    reg = m.registered & up.registered & ~misfit
    K = up.K_pinhole if up.K_pinhole is not None else up.K
    Pm = np.full_like(P, np.nan)
    Pm[reg] = projection_from_pose(K[reg], up.R[reg], up.C[reg])
    Xh, _ = triangulate(Pm, m.tracks, reg)
    pts = to_euclidean(Xh)
    # a track left with one registered view (the others misfit or not upgraded) has no point: its solve
    # returns that camera's centre, which projects to nothing (the temple ring, COLMAP's SIFT, seed 3)
    views = np.bincount(m.tracks.track[reg[m.tracks.image]], minlength=m.tracks.n_tracks)
    good = np.all(np.isfinite(pts), axis=1) & (views >= 2)
    t = m.tracks.select(good)
    colors = None if m.colors is None else m.colors[good]
    focal = {"focal_px": float(np.median(K[reg, 0, 0])), "unplaced": int(up.info.get("unplaced", 0)),
             "misfit": [m.names[i] for i in np.flatnonzero(misfit)],
             "focal_std_rel": up.info.get("focal_std_rel"), "focal_at_bound": bool(up.info.get("focal_at_bound", False))}
    info = dict(m.info, metric_upgrade=focal, projective_ba=projective_ba)
    return Model(m.names, m.sizes, reg, Pm, pts[good], t, K=K, R=up.R, C=up.C, colors=colors, metric=True, info=info)


def refines_focal(m: Model, options: PipelineOptions) -> bool:
    """Whether bundle adjustment refines `m`'s focal length (see PipelineOptions.refine_focal)."""
    if not m.metric or m.info.get("self_calibrated"):
        return True  # self-calibration's estimate
    return options.refine_focal == "on" or (options.refine_focal == "auto" and bool(m.info.get("focal_prior")))


def _median_focal(m: Model) -> float:
    return float(np.median(0.5 * (m.K[m.registered, 0, 0] + m.K[m.registered, 1, 1])))


def focal_warning(m: Model) -> str | None:
    """A note for the user when the focal length is in doubt: self-calibration could not pin it down, or
    bundle adjustment moved a prior (EXIF, --focal) far."""
    f = m.info.get("focal")
    if f and f["refined_in_ba"] and abs(f["final_px"] / f["prior_px"] - 1) > FOCAL_PRIOR_CHANGE:
        moved = (f"bundle adjustment moved the focal length from {f['prior_px']:.0f} px to {f['final_px']:.0f} px "
                 f"({100 * (f['final_px'] / f['prior_px'] - 1):+.0f} %)")
        if m.info.get("self_calibrated"):
            return (f"{moved}, where the calibration stage's self-calibration had put it: the images pin it down "
                    "poorly (a straight road, or a ring of views at one height around an object, is close to a critical "
                    "motion); give --focal or --calibration for a metric result")
        return f"{moved}, its prior: the EXIF or --focal value may be wrong for these images (a crop, a converter, a zoom)"
    up = m.info.get("metric_upgrade")
    if not up:
        return None
    std = up.get("focal_std_rel")
    if up.get("focal_at_bound") or (std is not None and np.isfinite(std) and std > 0.1):
        spread = "" if std is None or not np.isfinite(std) else f" (uncertain by about {100 * std:.0f} %)"
        return (f"the focal length ({up['focal_px']:.0f} px) is poorly determined by these images{spread}: "
                "the cameras barely rotate, which is close to a critical motion for self-calibration; "
                "give --focal or --calibration for a metric result")
    return None


# ---------------------------------------------------------------------------
# the whole run: one table of stages, which the command line, the GUI and the benchmarks all run


@dataclass(frozen=True)
class Stage:
    """One step of a run: what it reads, what it makes, and what of the input and options its output depends on."""

    name: str
    reports: tuple[str, ...]  # the progress stages (of STAGES) it reports and is timed under
    makes: tuple[str, ...]  # the Result fields it fills
    depends_on: Callable[[Path, PipelineOptions], object]  # beyond what the stages before it made
    run: Callable[["_Run", dict], dict]  # (the run, what is made so far) -> what it makes
    summary: Callable[[dict], dict]  # progress stage -> one line on what it made


@dataclass
class _Run:
    path: Path
    options: PipelineOptions
    progress: Progress | None
    cancel: Callable[[], bool] | None
    cache: str | Path | None
    refine_with: Callable


def _input_key(path: Path, o: PipelineOptions):
    return str(Path(path).resolve()), o.intrinsics, replace(o.frontend, threads=1)


def _cover_key(path: Path, o: PipelineOptions):
    return o.method, o.solver.cover, o.seed if o.method == AUTO else None  # auto samples matches to decide


def _input_summary(made: dict) -> dict:
    i = made["inputs"]
    g = i.graph
    tried, reused = g.info.get("n_pairs_tried", len(g.pairs)), g.info.get("pairs_cached", 0)
    return {"features": f"{g.n_images} images, {sum(len(k) for k in g.keypoints):,} keypoints"
                        + (" (cached)" if g.info.get("features_cached") else ""),
            "matching": f"{len(g.pairs)} verified pairs of {tried}" + (f" ({reused} cached)" if reused else "")
                        + f", {i.tracks.n_tracks:,} tracks; calibration: {i.calibration_source}"}


def _window_models(path: Path, source: str, options: PipelineOptions, graph: ViewGraph, report) -> list[Model]:
    """One calibration window through the uncalibrated pipeline (in a process of its own: it pickles). Its
    input's kind is "window", which the calibration stage leaves as it is."""
    window = Inputs("window", path, graph, build_tracks(graph), source)
    step = lambda stage, f, msg="": report((STAGES.index(stage) + f) / len(STAGES), msg)  # noqa: E731
    return run(path, options, step, inputs=window).models


def _calibrate(r: _Run, made: dict) -> dict:
    """An uncalibrated input of one camera self-calibrated first and made calibrated (`windowed_calibration`).

    A long input is calibrated on windows, whatever the method. A short image set (images or a database) is
    so in one piece when `auto` runs it: its own uncalibrated run (with BA, which fixes f) gives K, and the
    calibrated pipeline with that K as a prior gives the model, since it holds more of a hard set (README,
    "Self-calibrated, then calibrated"). An explicit method keeps the paper's uncalibrated path,
    self-calibrated in BA; so does a short input whose run fails the window checks (too few cameras, no
    focal length: a critical motion).
    """
    inputs = made["inputs"].uncalibrated()  # a rerun from this stage starts from the input as read
    g, o = inputs.graph, r.options
    long = needs_windows(g)
    short = not long and one_camera(g) and inputs.kind in ("images", "database") and o.method == AUTO
    if not (long or short):
        return {"inputs": inputs}
    # the windows run VC with the other defaults (BA, which is what fixes f) and the run's seed, so the K they
    # give does not hinge on the run's other settings and a change to those reuses it. VC, not auto: a
    # straight window is one line, where auto picks R4, and R4's one chain of triplets registered 28 of a
    # window's 60 cameras on the 150-camera scale scene (VC: all 60). A short input is the run itself, so it
    # keeps auto. They run as many at once as the front end's processes, whose number changes no result
    w = PipelineOptions(method="vc" if long else AUTO, intrinsics=Intrinsics("none"), frontend=o.frontend, seed=o.seed)
    reconstruct = partial(_window_models, inputs.path, inputs.calibration_source, w)
    try:
        K, info = calibrate_on_windows(g, reconstruct, o.frontend.threads, for_stage(r.progress, "calibration"),
                                       r.cancel)
    except ReconstructionError as e:
        if long:
            raise
        log.info("self-calibration of the whole input failed its checks (%s): it is reconstructed uncalibrated", e)
        return {"inputs": inputs}
    info["calibration_source"] = inputs.calibration_source
    (cx, cy), (sx, sy) = K[0, :2, 2], info["principal_point_spread_px"]
    if long:
        source = (f"self-calibrated on {info['windows_used']} of {len(info['windows'])} windows of "
                  f"{info['window_size']} images: focal {info['focal_px']:.1f} px (std {100 * info['focal_std_rel']:.1f} %)")
    else:
        std = info["windows"][0]["focal_std_rel"]
        source = (f"self-calibrated in one piece (its own uncalibrated run, {info['windows'][0]['registered']} of "
                  f"{g.n_images} images registered): focal {info['focal_px']:.1f} px"
                  + (f" (std {100 * std:.1f} %)" if np.isfinite(std) else ""))
    source += (f", refined in bundle adjustment; principal point ({cx:.1f}, {cy:.1f}) px, held"
               + (f" (the windows' std {sx:.1f} / {sy:.1f} px)" if np.isfinite(sx) else ""))
    return {"inputs": replace(inputs, graph=with_intrinsics(g, K, info), calibration_source=source,
                              focal_prior=True, windowed=True)}


def _calibration_summary(made: dict) -> dict:
    i = made["inputs"]
    if i.windowed:
        return {"calibration": i.calibration_source}
    return {"calibration": "calibrated input" if i.graph.calibrated else "self-calibration in one piece, in BA"}


def _cover(r: _Run, made: dict) -> dict:
    method, decision, cover = make_cover(made["inputs"].graph, r.options, r.progress)
    return {"method": method, "decision": decision, "cover": cover}


def _cover_summary(made: dict) -> dict:
    s = made["cover"].summary()
    return {"cover": f"method {made['method']} ({made['decision'].get('reason', '')}): {s['total']} triplets kept "
                     f"({s['collinear']} collinear) of {s['considered']} considered"}


def _averaging_summary(made: dict) -> dict:
    a = made["averaged"]
    nv = 0 if a.virtual is None else a.virtual.n
    return {"averaging": f"{a.method}, {a.result.iterations} iterations"
                         + (", converged" if a.result.converged else ", not converged")
                         + (f", {nv} virtual cameras" if nv else "")}


def _recovery_summary(made: dict) -> dict:
    ms, n = made["models_before_ba"], made["inputs"].graph.n_images
    return {"recovery": f"{len(ms)} model{'s' * (len(ms) != 1)}, {sum(m.n_registered for m in ms)} of {n} cameras, "
                        f"{_mean_error(ms):.3f} px"}


def _refine(r: _Run, made: dict) -> dict:
    before = made["models_before_ba"]
    if r.options.bundle_adjustment or any(not m.metric for m in before):
        models, notes = r.refine_with(before, r.options, r.progress, r.cancel, made["inputs"])
    else:
        models, notes = list(before), []
    notes = list(notes)
    if len(models) > 1:
        notes.append(f"the viewing graph falls apart: {len(models)} separate models")
        log.warning("%s", notes[-1])
    return {"models": models, "notes": notes}


def _refine_summary(made: dict) -> dict:
    if not made["options"].bundle_adjustment:
        return {"bundle_adjustment": "off"}
    return {"bundle_adjustment": f"{_mean_error(made['models_before_ba']):.3f} → {_mean_error(made['models']):.3f} px"}


STAGE_TABLE = (
    Stage("input", ("features", "matching"), ("inputs",), _input_key,
          lambda r, made: {"inputs": load_input(r.path, r.options, r.progress, r.cancel, r.cache)}, _input_summary),
    Stage("calibration", ("calibration",), ("inputs",), lambda p, o: (o.seed, o.method == AUTO),
          _calibrate, _calibration_summary),
    Stage("cover", ("cover",), ("method", "decision", "cover"), _cover_key,
          _cover, _cover_summary),
    Stage("averaging", ("averaging",), ("averaged",), lambda p, o: (o.solver, o.seed),
          lambda r, made: {"averaged": run_averaging(made["inputs"], made["cover"], r.options, r.progress, r.cancel)},
          _averaging_summary),
    Stage("recovery", ("recovery",), ("models_before_ba",), lambda p, o: (),  # reads o.solver: averaging's part
          lambda r, made: {"models_before_ba": run_recovery(made["inputs"], made["averaged"], r.options, r.progress,
                                                            r.cancel)},
          _recovery_summary),
    Stage("refine", ("bundle_adjustment",), ("models", "notes"),
          lambda p, o: (o.bundle_adjustment, o.refine_focal, o.resection), _refine, _refine_summary),
)
RUN_STAGES = tuple(s.name for s in STAGE_TABLE)


def first_stage_to_run(previous: Result | None, previous_path, path, options: PipelineOptions) -> str | None:
    """The first stage whose output `previous` (a result on `previous_path`) cannot provide; None if it provides all."""
    if previous is None or previous_path is None:
        return RUN_STAGES[0]
    for stage in STAGE_TABLE:
        if stage.depends_on(previous_path, previous.options) != stage.depends_on(path, options):
            return stage.name
    return None


def run(path: str | Path, options: PipelineOptions = PipelineOptions(), progress: Progress | None = None,
        cancel=None, cache: str | Path | None = None, previous: Result | None = None, start: str | None = None,
        on_stage: Callable[[StageEvent], None] | None = None, refine_with: Callable | None = None,
        inputs: Inputs | None = None, stop_after: str | None = None) -> Result:
    """Reconstruct `path` (image folder, COLMAP database or track file): every stage of STAGE_TABLE in turn.

    With `previous` and `start`, the stages before `start` are taken from `previous` (a result on the same
    input; see `first_stage_to_run`); with `inputs` (a scene the benchmarks built), the input stage is.
    `stop_after` ends the run after that stage (the result's models are then the last ones made).
    `on_stage` hears each progress stage start, finish (with its time and summary) or be reused.
    `refine_with` replaces `refine`, with its arguments (the GUI runs BA in a child process that Cancel stops).
    """
    t_start = time.perf_counter()
    set_threads(options.frontend.threads)  # the averaging's batches too (`core.batched`)
    r = _Run(Path(path), options, None, cancel, cache, refine_with or refine)
    first = RUN_STAGES.index(start) if previous is not None and start is not None else 0
    last = RUN_STAGES.index(stop_after) if stop_after is not None else len(STAGE_TABLE) - 1
    made: dict = {"options": options, "notes": []}
    timings: dict = {}
    emit = on_stage or (lambda event: None)
    for k, stage in enumerate(STAGE_TABLE[:last + 1]):
        if k < first:
            made.update({name: getattr(previous, name) for name in stage.makes})
            for s in stage.reports:
                timings[s] = float(previous.timings.get(s, 0.0))
                emit(StageEvent(s, "reused", summary="unchanged since the last run"))
            continue
        if k == 0 and inputs is not None:  # made by the caller, not timed here
            made["inputs"] = inputs
            for s in stage.reports:
                timings[s] = 0.0
                emit(StageEvent(s, "reused", summary="given"))
            continue
        _check(cancel)
        clock = _StageClock(stage.reports, progress, emit)
        r.progress = clock.progress
        made.update(stage.run(r, made))
        _check(cancel)  # a stage that stops early on cancel returns: do not use what it made
        summary = stage.summary(made)
        timings.update(clock.finish(summary))
        for s, line in summary.items():
            log.info("%s: %s", s.replace("_", " "), line)
    timings["total"] = time.perf_counter() - t_start if first == 0 else sum(timings.get(s, 0.0) for s in STAGES)
    made.setdefault("models_before_ba", [])  # stopped before recovery: no models yet
    made.setdefault("models", made["models_before_ba"])
    return Result(made["inputs"], made.get("method"), made.get("decision"), made.get("cover"), made.get("averaged"),
                  made["models_before_ba"], made["models"], timings, options, made["notes"])


class _StageClock:
    """Times a table stage's progress stages by the wall clock, from its progress: a stage runs from its first
    report (the first one from the start) until the next one begins."""

    def __init__(self, reports: tuple[str, ...], progress: Progress | None, emit):
        self.reports, self.outer, self.emit = reports, progress, emit
        self.times: dict = {}
        self.current, self.t0 = None, 0.0
        self._enter(reports[0])

    def _enter(self, stage: str) -> None:
        now = time.perf_counter()
        if self.current is not None:
            self.times[self.current] = now - self.t0
            self.emit(StageEvent(self.current, "finished", self.times[self.current]))
        self.current, self.t0 = stage, now
        self.emit(StageEvent(stage, "started"))

    def progress(self, stage: str, fraction: float, message: str = "") -> None:
        if stage != self.current and stage in self.reports[self.reports.index(self.current) + 1:]:
            self._enter(stage)
        if self.outer is not None:
            self.outer(stage, fraction, message)

    def finish(self, summary: dict) -> dict:
        """Every reported stage's time, in seconds (0 for one that never reported), each with its summary line."""
        self.times[self.current] = time.perf_counter() - self.t0
        for s in self.reports:
            self.times.setdefault(s, 0.0)
        for s in self.reports:
            self.emit(StageEvent(s, "finished", self.times[s], summary.get(s, "")))
        return self.times


CACHE_FILES = ("database.db", "database.db.linea.json", "database.db.colors.npz")


def cache_path(out: str | Path) -> Path:
    """Where features and matches of a run into `out` are cached: its COLMAP database."""
    return Path(out) / CACHE_FILES[0]


def write_outputs(result: Result, out: str | Path, overwrite: bool = False, cache: str | Path | None = None) -> Path:
    """report.json, cameras.json, points.ply and sparse/ in `out`, written atomically.

    The front end's cache (a COLMAP database with Linea's notes beside it),
    when given, is copied in too, so the next run into `out` reuses it.
    """
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        write_report(tmp / "report.json", result.report())
        write_cameras_json(tmp / "cameras.json", result.models, result.models_before_ba, result.calibrated)
        write_points(tmp / "points.ply", result.models)
        write_sparse_models(tmp / "sparse", result.models)
        if cache is not None:
            src = Path(cache)
            for name in CACHE_FILES:
                f = src.parent / name.replace(CACHE_FILES[0], src.name)
                if f.exists():
                    shutil.copy2(f, tmp / name)
    return Path(out)
