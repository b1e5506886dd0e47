"""The pipeline runner: core's stage functions on a worker QThread, never on the GUI thread.

`PipelineThread` calls the stages of `core.pipeline` one by one (so a rerun
can start at any stage and reuse the earlier outputs of the last result),
forwards core's `progress(stage, fraction, message)` as Qt signals, and
checks a thread-safe cancel flag. Bundle adjustment runs in a child process
(`subprocess_stage`) that Cancel terminates. The thread never touches a
widget: it only emits signals, which Qt queues to the GUI thread.

Cancel semantics: `cancel()` sets the flag and returns at once. The GUI
treats the run as over immediately (its last result was never replaced);
the thread winds down in the background within about a second (the front
end checks the flag between images and pairs, ADMM every iteration, BA is
terminated) and its late signals are ignored.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PySide6.QtCore import QThread, Signal

from core import pipeline
from core.errors import Cancelled, InputError, LineaError, ReconstructionError

from .staging import RUN_STAGES

log = logging.getLogger("app.run")

# Modules core imports lazily inside its stages. Importing a C extension holds the GIL for a
# few hundred milliseconds (pycolmap's module init), which would freeze the GUI thread if it
# first happened on the worker; `preload()` imports them on the GUI thread at start-up instead.
PRELOAD = ("pycolmap", "cv2", "scipy.sparse.csgraph", "scipy.optimize", "core.frontend.run", "core.io.images",
           "core.io.colmap_db", "core.io.calibration", "core.io.exif", "core.io.tracks_mat", "core.io.output",
           "core.refine.euclidean", "core.refine.projective", "core.refine.selfcalib", "core.io.colmap_model")


def preload() -> None:
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except Exception as e:  # a missing optional piece surfaces when its stage runs
            log.debug("preload %s: %s", name, e)


@dataclass
class RunRequest:
    """What to run: input, options, the project's cache, and what can be reused."""

    path: Path
    options: pipeline.PipelineOptions
    cache: Path | None = None
    previous: pipeline.Result | None = None  # the result whose earlier stages may be reused
    start: str = "input"  # first of staging.RUN_STAGES to compute
    ba_in_subprocess: bool = True


@dataclass
class RunRecord:
    """What a run did, for the status bar and the tests."""

    thread_ids: dict = field(default_factory=dict)  # progress stage -> thread ident that ran it
    started: dict = field(default_factory=dict)  # stage -> perf_counter at start
    reused: list = field(default_factory=list)


class PipelineThread(QThread):
    """One run of the pipeline. Create a new one per run."""

    progress = Signal(str, float, str)  # core progress stage, fraction in [0, 1], message
    stage_started = Signal(str)
    stage_finished = Signal(str, float, str)  # stage, seconds, one-line summary
    stage_reused = Signal(str, str)  # stage, why
    succeeded = Signal(object)  # core.pipeline.Result
    failed = Signal(str, str)  # "input" | "reconstruction" | "internal", message
    cancelled = Signal()

    PROGRESS_INTERVAL_S = 0.05

    def __init__(self, request: RunRequest, parent=None):
        super().__init__(parent)
        self.request = request
        self.record = RunRecord()
        self._cancel = threading.Event()
        self._stage = None
        self._last_emit = 0.0
        self._kind = None
        self.setObjectName("linea-pipeline")

    # ------------------------------------------------------------------ control (any thread)
    def cancel(self) -> None:
        self._cancel.set()

    def is_cancelled(self) -> bool:
        return self._cancel.is_set()

    # ------------------------------------------------------------------ worker thread
    def _enter(self, stage: str) -> None:
        if stage != self._stage:
            self._stage = stage
            self.record.thread_ids[stage] = threading.get_ident()
            self.record.started[stage] = time.perf_counter()
            self.stage_started.emit(stage)

    def _progress(self, stage: str, fraction: float, message: str = "") -> None:
        if self._kind == "images" and stage in ("features", "matching"):
            # the front end reports one fraction: features 0-0.5, matching 0.5-1
            fraction = fraction / 0.5 if stage == "features" else (fraction - 0.5) / 0.5
        fraction = float(min(max(fraction, 0.0), 1.0))
        if stage == "matching" and self._stage == "features":
            self.stage_finished.emit("features", time.perf_counter() - self.record.started["features"], "")
        self._enter(stage)
        now = time.perf_counter()
        if now - self._last_emit >= self.PROGRESS_INTERVAL_S or fraction >= 1.0:
            self._last_emit = now
            self.progress.emit(stage, fraction, message)

    def _check(self) -> None:
        if self._cancel.is_set():
            raise Cancelled("cancelled by the user")

    def run(self) -> None:  # noqa: C901 - one linear sequence of stages
        req = self.request
        _lower_priority()
        try:
            result = self._run(req)
        except Cancelled:
            log.info("run cancelled")
            self.cancelled.emit()
            return
        except InputError as e:
            log.error("%s", e)
            self.failed.emit("input", str(e))
            return
        except ReconstructionError as e:
            log.error("cannot reconstruct: %s", e)
            self.failed.emit("reconstruction", str(e))
            return
        except LineaError as e:
            log.error("%s", e)
            self.failed.emit("input", str(e))
            return
        except MemoryError:
            log.error("out of memory")
            self.failed.emit("internal", "Linea ran out of memory on this input.")
            return
        except Exception as e:  # a bug: keep the app alive, say what happened, details to the log
            import traceback

            log.error("internal error: %s: %s (set the log level to Debug for the traceback)", type(e).__name__, e)
            log.debug("%s", traceback.format_exc())
            self.failed.emit("internal", f"{type(e).__name__}: {e}")
            return
        if self._cancel.is_set():
            self.cancelled.emit()
            return
        self.succeeded.emit(result)

    def _run(self, req: RunRequest) -> pipeline.Result:
        t_start = time.perf_counter()
        o = req.options
        prev = req.previous
        start = RUN_STAGES.index(req.start)
        cancel = self._cancel.is_set
        timings = {}

        # input: features + matching (images), or a database / track file
        if start <= 0 or prev is None:
            self._enter("features")
            inputs = pipeline.load_input(req.path, o, self._progress, cancel, req.cache)
            self._kind = inputs.kind
            timings["features"] = float(inputs.timings.get("features", 0.0))
            timings["matching"] = float(inputs.timings.get("matching", 0.0))
            g = inputs.graph
            self._enter("matching")
            cached = g.info.get("features_cached")
            self.stage_finished.emit("features", timings["features"],
                                     f"{g.n_images} images, {sum(len(k) for k in g.keypoints):,} keypoints"
                                     + (" (cached)" if cached else ""))
            tried = g.info.get("n_pairs_tried", len(g.pairs))
            reused = g.info.get("pairs_cached", 0)
            self.stage_finished.emit("matching", timings["matching"],
                                     f"{len(g.pairs)} verified pairs of {tried}" + (f" ({reused} cached)" if reused else ""))
            log.info("input: %s, %d images, %d verified pairs, %d tracks; calibration: %s", inputs.kind, g.n_images,
                     len(g.pairs), inputs.tracks.n_tracks, inputs.calibration_source)
        else:
            inputs = prev.inputs
            for s in ("features", "matching"):
                timings[s] = float(prev.timings.get(s, 0.0))
                self.record.reused.append(s)
                self.stage_reused.emit(s, "unchanged since the last run")
        self._check()

        # cover
        if start <= 1:
            self._enter("cover")
            t = time.perf_counter()
            method, decision, cover = pipeline.make_cover(inputs.graph, o, self._progress)
            timings["cover"] = time.perf_counter() - t
            s = cover.summary()
            self.stage_finished.emit("cover", timings["cover"],
                                     f"{method}: {s['total']} triplets, {s['collinear']} collinear, of {s['considered']}")
            log.info("cover: method %s (%s); %d triplets kept (%d collinear) of %d considered", method,
                     decision.get("reason", ""), s["total"], s["collinear"], s["considered"])
        else:
            method, decision, cover = prev.method, prev.decision, prev.cover
            timings["cover"] = float(prev.timings.get("cover", 0.0))
            self.record.reused.append("cover")
            self.stage_reused.emit("cover", "unchanged since the last run")
        self._check()

        # averaging
        if start <= 2:
            self._enter("averaging")
            t = time.perf_counter()
            averaged = pipeline.run_averaging(inputs, cover, o, self._progress, cancel)
            self._check()  # ADMM stops early on cancel and returns; do not use that result
            timings["averaging"] = time.perf_counter() - t
            r = averaged.result
            nv = 0 if averaged.virtual is None else averaged.virtual.n
            self.stage_finished.emit("averaging", timings["averaging"],
                                     f"{averaged.method}, {r.iterations} iterations"
                                     + (", converged" if r.converged else ", not converged")
                                     + (f", {nv} virtual cameras" if nv else ""))
            log.info("averaging: %s, %d iterations (%s), %d virtual cameras", averaged.method, r.iterations,
                     "converged" if r.converged else "not converged", nv)
        else:
            averaged = prev.averaged
            timings["averaging"] = float(prev.timings.get("averaging", 0.0))
            self.record.reused.append("averaging")
            self.stage_reused.emit("averaging", "unchanged since the last run")
        self._check()

        # recovery
        if start <= 3:
            self._enter("recovery")
            t = time.perf_counter()
            before = pipeline.run_recovery(inputs, averaged, o, self._progress, cancel)
            timings["recovery"] = time.perf_counter() - t
            n_reg = sum(m.n_registered for m in before)
            self.stage_finished.emit("recovery", timings["recovery"],
                                     f"{len(before)} model{'s' * (len(before) != 1)}, {n_reg} of {inputs.graph.n_images} cameras")
            log.info("recovery: %d model(s), %d of %d cameras, reprojection error %.3f px", len(before), n_reg,
                     inputs.graph.n_images, _mean_error(before))
        else:
            before = prev.models_before_ba
            timings["recovery"] = float(prev.timings.get("recovery", 0.0))
            self.record.reused.append("recovery")
            self.stage_reused.emit("recovery", "unchanged since the last run")
        self._check()

        # refinement: BA (and, uncalibrated, projective BA + metric upgrade)
        self._enter("bundle_adjustment")
        t = time.perf_counter()
        needs_work = o.bundle_adjustment or any(not m.metric for m in before)
        if not needs_work:
            models, notes = list(before), []
        elif req.ba_in_subprocess:
            from .subprocess_stage import refine_in_subprocess

            models, notes = refine_in_subprocess(before, o, self._progress, cancel, inputs)
        else:
            models, notes = pipeline.refine(before, o, self._progress, cancel, inputs)
        timings["bundle_adjustment"] = time.perf_counter() - t
        self._check()
        err0, err = _mean_error(before), _mean_error(models)
        self.stage_finished.emit("bundle_adjustment", timings["bundle_adjustment"],
                                 f"{err0:.2f} → {err:.2f} px" if o.bundle_adjustment else "off")
        if o.bundle_adjustment:
            log.info("bundle adjustment: reprojection error %.3f px -> %.3f px", err0, err)
        if len(models) > 1:
            note = f"the viewing graph falls apart: {len(models)} separate models"
            log.warning("%s", note)
            notes = list(notes) + [note]
        timings["total"] = time.perf_counter() - t_start if start == 0 else sum(
            timings.get(k, 0.0) for k in ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment"))
        return pipeline.Result(inputs, method, decision, cover, averaged, before, models, timings, o, list(notes))


def _lower_priority(step: int = 5) -> None:
    """Run this worker thread, and the processes it spawns, at a lower CPU priority than the GUI.

    On a machine with few cores the feature-matching pool and the BA process
    can take every core; the window must still get the CPU to repaint. On
    Linux the nice value is per thread and a spawned child inherits the
    value of the thread that spawned it, so renicing this thread covers the
    pool and the BA child too. Elsewhere (or without permission) this does nothing.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + step))
    except (AttributeError, OSError) as e:
        log.debug("could not lower the worker's priority: %s", e)


def _mean_error(models) -> float:
    e = [m.reprojection_errors() for m in models]
    e = np.concatenate(e) if e else np.zeros(0)
    return float(e.mean()) if len(e) else float("nan")
