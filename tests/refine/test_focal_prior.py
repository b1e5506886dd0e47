"""A focal length from EXIF or --focal is a prior that bundle adjustment refines; a calibration file's is kept."""

from dataclasses import replace

import numpy as np
import pytest

from core import pipeline
from core.tracks import build_tracks
from core.pipeline import Inputs, PipelineOptions
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


@pytest.fixture(scope="module")
def scene_and_models(tmp_path_factory):
    s = make_scene(SceneOptions(layout="ring", n_cameras=12, n_points=1200, seed=3))
    graph = measure(s, MeasureOptions(noise_px=0.5, calibrated=True, seed=3))
    inputs = Inputs("synthetic", tmp_path_factory.mktemp("focal"), graph, build_tracks(graph), "ground truth")
    o = PipelineOptions(method="vc")
    _, _, cover = pipeline.make_cover(graph, o)
    before = pipeline.run_recovery(inputs, pipeline.run_averaging(inputs, cover, o), o)
    return s, before


def _with_prior(models, factor: float, prior: bool):
    """The models with their focal length `factor` times the truth, marked as a prior or a calibration."""
    out = []
    for m in models:
        K = m.K.copy()
        K[:, 0, 0] *= factor
        K[:, 1, 1] *= factor
        out.append(replace(m, K=K, info=dict(m.info, focal_prior=prior)))
    return out


@pytest.mark.parametrize("prior,mode,refined", [(True, "auto", True), (False, "auto", False), (False, "on", True),
                                                (True, "off", False)])
def test_a_prior_is_refined_and_a_calibration_kept(scene_and_models, prior, mode, refined):
    s, before = scene_and_models
    f_true = float(np.median(before[0].K[before[0].registered, 0, 0]))
    models, notes = pipeline.refine(_with_prior(before, 1.05, prior), PipelineOptions(refine_focal=mode))
    m = models[0]
    f = float(np.median(m.K[m.registered, 0, 0]))
    assert m.info["focal"]["refined_in_ba"] is refined
    assert m.info["focal"]["prior_px"] == pytest.approx(1.05 * f_true)
    if refined:
        assert abs(f / f_true - 1) < 0.005  # 5 % off going in: BA finds the truth within 0.5 %
    else:
        assert f == pytest.approx(1.05 * f_true, rel=1e-12)
    assert not notes  # a 5 % move is no cause for a note


def test_a_prior_that_bundle_adjustment_moves_far_is_reported(scene_and_models):
    _, before = scene_and_models
    models, notes = pipeline.refine(_with_prior(before, 1.25, True), PipelineOptions())
    assert models[0].info["focal"]["refined_in_ba"]
    assert len(notes) == 1 and "moved the focal length from" in notes[0] and "its prior" in notes[0] and "-2" in notes[0]
