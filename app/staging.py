"""Which stages a rerun must recompute, given the last result and the new settings.

A rerun after changing only a cover threshold should not match features
again, and one that only toggles bundle adjustment should not average again.
Each stage's output depends on the input and on a slice of the options; the
first stage whose slice changed, and every stage after it, run again. (The
front end's COLMAP database cache in the project folder also makes a full
rerun skip extraction and matching; this goes further and skips whole
in-memory stages.)
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from core.pipeline import PipelineOptions

# the stages the GUI runs, in order; "input" is features + matching (or reading a database / track file)
RUN_STAGES = ("input", "cover", "averaging", "recovery", "refine")
# how the GUI's stages map onto core's progress stage names
PROGRESS_STAGES = ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment")
STAGE_OF_PROGRESS = {"features": "input", "matching": "input", "cover": "cover", "averaging": "averaging",
                     "recovery": "recovery", "bundle_adjustment": "refine"}
LABELS = {"features": "Features", "matching": "Matching", "cover": "Triplet cover", "averaging": "Averaging",
          "recovery": "Recovery", "bundle_adjustment": "Bundle adjustment"}


def _input_key(path, o: PipelineOptions):
    # threads change speed only
    return (str(Path(path).resolve()), o.calibration, o.focal, o.uncalibrated, replace(o.frontend, threads=1))


def _cover_key(o: PipelineOptions):
    return (o.method, o.solver.cover)


def _solver_key(o: PipelineOptions):
    return (o.solver, o.seed)


def first_stage_to_run(previous, previous_path, path, options: PipelineOptions) -> str | None:
    """The first of RUN_STAGES whose output the previous result cannot provide; None when it provides all."""
    if previous is None or previous_path is None:
        return "input"
    old = previous.options
    if _input_key(previous_path, old) != _input_key(path, options):
        return "input"
    if _cover_key(old) != _cover_key(options):
        return "cover"
    if _solver_key(old) != _solver_key(options):
        return "averaging"
    if (old.bundle_adjustment, old.refine_focal, old.resection) != (options.bundle_adjustment, options.refine_focal,
                                                                     options.resection):
        return "refine"
    return None  # the same settings: the result is up to date
