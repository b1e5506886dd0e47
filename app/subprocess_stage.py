"""Run the refinement stage in a child process, so Cancel can terminate it at once.

Bundle adjustment spends its time inside pycolmap's C++ (Ceres), and the
projective refinement of uncalibrated runs in long numpy/scipy calls; neither
can be interrupted promptly from Python. The GUI runs `core.pipeline.refine`
in a spawned child instead (`core.parallel.run_in_processes`, which also runs
the calibration windows): the child sends progress and log lines back, and
Cancel terminates it. The parent's data is never touched by the child, so a
cancelled BA leaves nothing half-written.

This module must not import Qt: the spawned child imports it to find its
target function.
"""

from __future__ import annotations

from core.errors import Cancelled
from core.parallel import run_in_processes

STAGE = "bundle_adjustment"  # the one progress stage that refine reports


def _refine(models, options, inputs, report):
    """Child side: `core.pipeline.refine`, its progress as report(fraction, message)."""
    from core.pipeline import refine

    return refine(models, options, progress=lambda stage, fraction, message="": report(fraction, message),
                  inputs=inputs)


def refine_in_subprocess(models, options, progress=None, cancel=None, inputs=None):
    """`core.pipeline.refine` in a spawned child; `cancel()` terminates it within 0.1 s.

    Returns (models, notes) like `refine`. Raises Cancelled on cancel, the
    child's InputError / ReconstructionError as such, and ReconstructionError
    when the child dies without an answer.
    """
    forward = None if progress is None else (lambda k, fraction, message: progress(STAGE, fraction, message))
    try:
        return run_in_processes(_refine, [(models, options, inputs)], 1, cancel, forward,
                                what="the bundle adjustment process")[0]
    except Cancelled:
        raise Cancelled("bundle adjustment cancelled by the user") from None
