"""`linea reconstruct` and `linea benchmark`: the command-line contract of EVALUATION.md.

User errors (bad input, nothing to reconstruct, Ctrl-C) end in one line on
stderr and a non-zero exit code (the table in `core.errors`), never in a
traceback. `linea --help` imports no solver module, so it answers at once:
each subcommand's options are built only when that subcommand runs.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from .errors import (EXIT_CANCELLED, EXIT_INPUT, EXIT_INTERNAL, EXIT_OK, EXIT_RECONSTRUCTION, Cancelled, InputError,
                     LineaError, ReconstructionError)


class StageProgress:
    """A progress bar per stage on a terminal, plain log lines otherwise."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.stage = None
        self.last = -1.0
        self.t0 = time.perf_counter()

    def __call__(self, stage: str, fraction: float, message: str = ""):
        fraction = min(max(fraction, 0.0), 1.0)
        if stage != self.stage:
            self.finish()
            self.stage, self.last, self.t0 = stage, -1.0, time.perf_counter()
        if self.tty:
            width = 30
            done = int(round(fraction * width))
            bar = "#" * done + "-" * (width - done)
            line = f"\r{stage:<18} [{bar}] {100 * fraction:5.1f}%  {message[:60]:<60}"
            self.stream.write(line)
            self.stream.flush()
        elif fraction - self.last >= 0.1 or fraction >= 1.0 and self.last < 1.0:
            self.last = fraction
            self.stream.write(f"[{stage}] {100 * fraction:.0f}% {message}\n")
            self.stream.flush()

    def finish(self):
        if self.tty and self.stage is not None:
            self.stream.write("\n")
            self.stream.flush()
        self.stage = None


def _parser(command: str | None) -> argparse.ArgumentParser:
    """The command line; only `command`'s own options are built, since they import the modules whose defaults
    they show."""
    parser = argparse.ArgumentParser(prog="linea", description="Global structure from motion for collinear cameras.",
                                     epilog="Without a subcommand, `linea [PATH]` opens the desktop application "
                                            "(`linea-gui --help` lists its options).")
    sub = parser.add_subparsers(dest="command", required=True)
    reconstruct_parser = sub.add_parser("reconstruct", help="reconstruct an image folder, a COLMAP database or a track file")
    benchmark_parser = sub.add_parser("benchmark", help="measure Linea against its peers")
    if command == "reconstruct":
        _reconstruct_arguments(reconstruct_parser)
    elif command == "benchmark":
        from .benchmark.cli import add_arguments

        add_arguments(benchmark_parser)
    return parser


def _reconstruct_arguments(p):
    from .averaging.admm import ESSENTIAL_CONSTRAINTS, AveragingOptions
    from .frontend.features import BACKENDS, FeatureOptions
    from .graph.cover import CoverOptions
    from .methods import AUTO, CHOICES
    from .pipeline import REFINE_FOCAL, PipelineOptions
    from .solver import REFINE_STEPS, VIRTUAL_CAMERAS, SolverOptions

    p.add_argument("input", help="image folder, COLMAP database (.db) or track file (.mat)")
    p.add_argument("--out", required=True, help="output folder (report.json, cameras.json, sparse/, points.ply)")
    p.add_argument("--method", default=AUTO, choices=CHOICES,
                   help="auto picks R4 for uncalibrated input whose whole set of cameras is on one line, VC otherwise")
    cal = p.add_mutually_exclusive_group()
    cal.add_argument("--calibration", help="KITTI calib.txt, 3x3 K.txt, or COLMAP cameras.txt/cameras.bin")
    cal.add_argument("--focal", type=float, help="focal length in pixels (principal point at the image centre)")
    cal.add_argument("--uncalibrated", action="store_true",
                     help="ignore any intrinsics: projective reconstruction + self-calibration (with auto, an "
                          "image set of one size then runs calibrated with that K)")
    p.add_argument("--features", default=FeatureOptions.backend, choices=BACKENDS,
                   help="SIFT extractor: OpenCV's (default, fast) or COLMAP's (more matches on small or low-contrast "
                        "photos, 2 to 5 times the front end's time)")
    p.add_argument("--pairing", default="sequential", choices=["sequential", "exhaustive"])
    p.add_argument("--overlap", type=int, default=10, help="sequential pairing: match each image with the next N")
    p.add_argument("--refine", default=SolverOptions.refine, choices=REFINE_STEPS,
                   help="calibrated: after the paper's chain (none), also use measured pair rotations and "
                        "re-average them (rotations), then also re-solve the centres from all tracks (tracks)")
    p.add_argument("--virtual-cameras", default=SolverOptions.virtual_cameras, choices=VIRTUAL_CAMERAS,
                   help="VC: build the paper's virtual cameras (on), leave them out (off), or auto: on except for "
                        "calibrated runs with --refine tracks, where they were measured to change nothing")
    p.add_argument("--no-virtual-cameras", dest="virtual_cameras", action="store_const", const="off",
                   help="the same as --virtual-cameras off")
    p.add_argument("--essential-constraints", default=AveragingOptions.essential_constraints, choices=ESSENTIAL_CONSTRAINTS,
                   help="calibrated averaging (GESFM, and VC's): the paired spectrum and essential blocks (spectral), "
                        "or the paper's eq. 8 in full, X + Y a block rotation too (eq8)")
    p.add_argument("--refine-focal", choices=REFINE_FOCAL, default=PipelineOptions.refine_focal,
                   help="bundle adjustment and a calibrated focal length: auto (default) refines a prior from EXIF, "
                        "--focal or a database and keeps a calibration file's; on refines any; off keeps any")
    p.add_argument("--no-ba", action="store_true", help="skip bundle adjustment")
    p.add_argument("--no-resection", action="store_true",
                   help="do not register the images that no triplet placed from the model's points")
    p.add_argument("--threads", type=int, default=0, help="worker processes for features, matching and a long uncalibrated input's calibration windows, "
                   "and threads for the averaging's projections and the triangulations (0: all cores; the result does not "
                   "depend on it)")
    p.add_argument("--seed", type=int, default=0, help="random seed (RANSAC, sampling); the run is deterministic for a seed")
    p.add_argument("--angle-threshold", type=float, default=CoverOptions.angle_cos_threshold,
                   help="a triplet is collinear when max |cos| of its translation angles is at least this")
    p.add_argument("--epipole-threshold", type=float, default=CoverOptions.epipole_threshold,
                   help="uncalibrated: a triplet is collinear when its epipole ratio is below this")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return p


def _options_from_args(a):
    from .averaging.admm import AveragingOptions
    from .frontend.features import FeatureOptions
    from .frontend.run import FrontendOptions
    from .graph.cover import CoverOptions
    from .parallel import thread_count
    from .pipeline import Intrinsics, PipelineOptions
    from .solver import SolverOptions

    if a.overlap < 1:
        raise InputError("--overlap must be at least 1")
    threads = thread_count(a.threads)
    frontend = FrontendOptions(features=FeatureOptions(backend=a.features), pairing=a.pairing, overlap=a.overlap,
                               threads=threads)
    cover = CoverOptions(angle_cos_threshold=a.angle_threshold, epipole_threshold=a.epipole_threshold)
    return PipelineOptions(method=a.method, intrinsics=Intrinsics.from_flags(a.calibration, a.focal, a.uncalibrated),
                           refine_focal=a.refine_focal,
                           frontend=frontend,
                           solver=SolverOptions(cover=cover, refine=a.refine,
                                                virtual_cameras=a.virtual_cameras,
                                                averaging=AveragingOptions(essential_constraints=a.essential_constraints)),
                           bundle_adjustment=not a.no_ba, resection=not a.no_resection, seed=a.seed)


def reconstruct(a) -> int:
    from . import pipeline
    from .io import output

    out = Path(a.out)
    if out.exists() and not a.overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")
    options = _options_from_args(a)
    progress = None if a.quiet else StageProgress()
    # the front end's cache lives in the output folder; work on a copy so a failed run leaves it as it was
    try:  # fails before any work when the output cannot be written (a file in the path, no permission)
        work = Path(tempfile.mkdtemp(prefix=".linea-cache-", dir=out.parent if out.parent.exists() else None))
    except OSError as e:
        raise InputError(f"{out}: cannot write the output folder here ({e.strerror})") from None
    try:
        cache = work / pipeline.CACHE_FILES[0]
        for name in pipeline.CACHE_FILES:
            if (out / name).exists():
                shutil.copy2(out / name, work / name)
        result = pipeline.run(a.input, options, progress=progress, cache=cache)
        if progress:
            progress.finish()
        pipeline.write_outputs(result, out, overwrite=a.overwrite, cache=cache)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    r = result.report()
    print(f"{r['method']}: registered {r['n_registered']} of {r['n_images']} images, {output.reprojection_summary(r)}, "
          f"{r['triplets']['total']} triplets ({r['triplets']['collinear']} collinear, "
          f"{r['triplets']['virtual_cameras']} virtual cameras), {r['timings_s']['total']:.1f} s -> {out}")
    for note in result.notes:
        print(f"note: {note}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    # one BLAS thread: the batched small problems gain nothing from more, and a loaded
    # machine made a 770 x 770 Cholesky 100x slower with the default thread pool
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    argv = sys.argv[1:] if argv is None else argv
    a = _parser(argv[0] if argv else None).parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2  # Ceres and COLMAP print their progress otherwise
    try:
        if a.command == "reconstruct":
            return reconstruct(a)
        return a.func(a)
    except InputError as e:
        print(f"linea: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except ReconstructionError as e:
        print(f"linea: cannot reconstruct: {e}", file=sys.stderr)
        return EXIT_RECONSTRUCTION
    except (Cancelled, KeyboardInterrupt):
        print("linea: cancelled", file=sys.stderr)
        return EXIT_CANCELLED
    except LineaError as e:
        print(f"linea: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except Exception as e:  # a bug, not a user error: one line here, the details in a log file
        log_file = Path(tempfile.gettempdir()) / "linea-crash.log"
        import traceback

        log_file.write_text(traceback.format_exc())
        print(f"linea: internal error: {type(e).__name__}: {e} (details in {log_file}; please report it)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
