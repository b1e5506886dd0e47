"""The pipeline runner: core's stage functions on a worker QThread, never on the GUI thread.

`PipelineThread` runs `core.pipeline.run`, the same stage table as the
command line (a rerun starts at a later stage and reuses the earlier outputs
of the last result), turns core's progress and stage events into Qt
signals, and holds a thread-safe cancel flag. Bundle adjustment runs in a child process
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

from PySide6.QtCore import QThread, Signal

from core import pipeline
from core.errors import Cancelled, InputError, LineaError, ReconstructionError
from core.progress import StageEvent

from .subprocess_stage import refine_in_subprocess

log = logging.getLogger("app.run")

# Third-party C extensions that core imports only where it uses them, so that a spawned pool worker or
# `linea --help` does not pay for them. Importing one holds the GIL for a few hundred milliseconds
# (pycolmap's module init), which would freeze the GUI thread if it first happened on the worker;
# `preload()` imports them on the GUI thread at start-up instead. Core's own modules need no preloading:
# `core.pipeline` imports every stage.
PRELOAD = ("pycolmap", "cv2", "scipy.sparse.csgraph", "scipy.optimize", "scipy.io")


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
    start: str = "input"  # first of core.pipeline.RUN_STAGES to compute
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
        self._last_emit = 0.0
        self.setObjectName("linea-pipeline")

    # ------------------------------------------------------------------ control (any thread)
    def cancel(self) -> None:
        self._cancel.set()

    def is_cancelled(self) -> bool:
        return self._cancel.is_set()

    # ------------------------------------------------------------------ worker thread
    def _on_stage(self, event: StageEvent) -> None:
        if event.kind == "started":
            self.record.thread_ids[event.stage] = threading.get_ident()
            self.record.started[event.stage] = time.perf_counter()
            self.stage_started.emit(event.stage)
        elif event.kind == "finished":
            self.stage_finished.emit(event.stage, event.seconds, event.summary)
        else:
            self.record.reused.append(event.stage)
            self.stage_reused.emit(event.stage, event.summary)

    def _progress(self, stage: str, fraction: float, message: str = "") -> None:
        now = time.perf_counter()
        fraction = float(min(max(fraction, 0.0), 1.0))
        if now - self._last_emit >= self.PROGRESS_INTERVAL_S or fraction >= 1.0:
            self._last_emit = now
            self.progress.emit(stage, fraction, message)

    def run(self) -> None:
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
        return pipeline.run(req.path, req.options, self._progress, self._cancel.is_set, req.cache,
                            previous=req.previous, start=req.start, on_stage=self._on_stage,
                            refine_with=refine_in_subprocess if req.ba_in_subprocess else None)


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
