"""`pipeline.run` walks the one stage table: stage events in order, reruns that reuse what did not change."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from core import pipeline
from core.tracks import build_tracks
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


@pytest.fixture(scope="module")
def inputs():
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=480, seed=1))
    g = measure(scene, MeasureOptions(noise_px=0.3, calibrated=True, seed=1))
    return pipeline.Inputs("tracks", Path("synthetic"), g, build_tracks(g), "synthetic (exact K)")


def test_stages_report_in_table_order_and_a_rerun_reuses_the_unchanged_ones(inputs):
    o = pipeline.PipelineOptions(bundle_adjustment=False)
    events = []
    first = pipeline.run(inputs.path, o, inputs=inputs, on_stage=events.append)
    assert [(e.stage, e.kind) for e in events] == (
        [("features", "reused"), ("matching", "reused")]
        + [(s, k) for s in ("calibration", "cover", "averaging", "recovery", "bundle_adjustment")
           for k in ("started", "finished")])
    finished = {e.stage: e for e in events if e.kind == "finished"}
    assert all(finished[s].seconds == first.timings[s] for s in finished)
    assert "triplets kept" in finished["cover"].summary and finished["bundle_adjustment"].summary == "off"
    assert finished["calibration"].summary == "calibrated input" and first.inputs is inputs

    # the seed is the calibration's (a long uncalibrated input's windows run with it), so it reruns from
    # there; auto's samples make it the cover's too, and a given method's is averaging's
    assert pipeline.first_stage_to_run(first, inputs.path, inputs.path, replace(o, seed=3)) == "calibration"
    o2 = replace(o, solver=replace(o.solver, max_triplet_matches=200))
    assert pipeline.first_stage_to_run(first, inputs.path, inputs.path, o2) == "averaging"
    events.clear()
    second = pipeline.run(inputs.path, o2, previous=first, start="averaging", on_stage=events.append)
    assert second.inputs is first.inputs and second.cover is first.cover and second.averaged is not first.averaged
    assert [e.stage for e in events if e.kind == "reused"] == ["features", "matching", "calibration", "cover"]
    assert second.timings["total"] == pytest.approx(sum(second.timings[s] for s in pipeline.STAGES))


def test_a_run_can_stop_before_refinement(inputs):
    r = pipeline.run(inputs.path, pipeline.PipelineOptions(), inputs=inputs, stop_after="recovery")
    assert r.models is r.models_before_ba and "bundle_adjustment" not in r.timings


def test_a_run_can_stop_after_the_cover(inputs):
    r = pipeline.run(inputs.path, pipeline.PipelineOptions(), inputs=inputs, stop_after="cover")
    assert r.cover is not None and r.cover.kept.any() and r.method in ("vc", "r4")
    assert r.averaged is None and r.models == [] and "averaging" not in r.timings
