"""The app's Qt-free parts (layouts, stage planning, option files, projects, view data, the
off-screen 3D scene), and the settings panel's contract with core's defaults.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app import layout, project, scene_build
from app.options_io import options_from_dict, options_to_dict
from core.errors import InputError
from core.pipeline import Intrinsics, PipelineOptions, first_stage_to_run
from tests.helpers import assert_same_tree, synthetic_result


@pytest.fixture(scope="module")
def mixed():
    return synthetic_result("mixed")


def test_spring_layout_is_deterministic_and_finite():
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]])
    a = layout.spring_layout(4, edges, np.arange(5) + 1.0, seed=3)
    b = layout.spring_layout(4, edges, np.arange(5) + 1.0, seed=3)
    assert np.array_equal(a, b) and np.all(np.isfinite(a))
    assert np.ptp(a, axis=0).max() == pytest.approx(1.0)
    d = np.linalg.norm(a[:, None] - a[None], axis=2)[np.triu_indices(4, 1)]
    assert d.min() > 0.05  # nodes do not collapse


def test_sequence_layout_of_triplets_is_one_to_one():
    n = 12
    t = np.array([(a, b, c) for a in range(n) for b in range(a + 1, n) for c in range(b + 1, n)])
    p = layout.sequence_layout_triplets(t)
    assert len(np.unique(np.round(p, 9), axis=0)) == len(t)
    consecutive = (t[:, 2] - t[:, 0]) == 2
    assert np.allclose(p[consecutive, 1], p[consecutive, 1].max())  # one bottom row (screen y down)


def test_plan_positions_keep_a_straight_path_straight():
    C = np.c_[np.zeros(10), np.zeros(10), np.arange(10.0)]
    p = layout.plan_positions(C, up=np.array([0, -1.0, 0]))
    assert np.linalg.matrix_rank(p - p.mean(0), tol=1e-9) == 1


def test_options_round_trip_through_json():
    o = PipelineOptions(method="r4", intrinsics=Intrinsics("focal", focal=700.0))
    o = replace(o, solver=replace(o.solver, cover=replace(o.solver.cover, angle_cos_threshold=0.99)))
    unknown = []
    back = options_from_dict(options_to_dict(o), unknown=unknown)
    assert back == o and unknown == []
    d = options_to_dict(o)
    d["solver"]["cover"]["no_such_option"] = 1
    back = options_from_dict(d, unknown=unknown)
    assert back == o and unknown == ["solver.cover.no_such_option"]


def test_settings_saved_with_three_calibration_keys_read_as_one_intrinsics_value():
    """Projects of format 2 kept --calibration, --focal and --uncalibrated apart, and the solver its own seed."""
    old = {"calibration": None, "focal": 650.0, "uncalibrated": False, "seed": 3, "solver": {"seed": 3}}
    unknown = []
    o = options_from_dict(old, unknown=unknown)
    assert o.intrinsics == Intrinsics("focal", focal=650.0) and o.seed == 3 and unknown == []
    assert options_from_dict({"uncalibrated": True}).intrinsics == Intrinsics("none")
    assert options_from_dict({"calibration": "K.txt", "focal": None}).intrinsics == Intrinsics("file", file="K.txt")
    with pytest.raises(InputError, match="at most one"):
        options_from_dict({"calibration": "K.txt", "focal": 650.0})


def test_intrinsics_is_one_checked_choice():
    from core.pipeline import INTRINSICS_SOURCES
    from app.settings_panel import CALIBRATIONS

    assert [k for k, _, _ in CALIBRATIONS] and {k for k, _, _ in CALIBRATIONS} == set(INTRINSICS_SOURCES)
    for bad in (dict(source="focal"), dict(source="focal", focal=-1.0), dict(source="focal", focal=float("nan")),
                dict(source="file"), dict(source="auto", focal=700.0), dict(source="none", file="K.txt"),
                dict(source="exif")):
        with pytest.raises(InputError):
            Intrinsics(**bad)
    with pytest.raises(InputError, match="at most one of --calibration, --focal and --uncalibrated"):
        Intrinsics.from_flags("K.txt", None, True)
    assert Intrinsics.from_flags() == Intrinsics() and Intrinsics.from_flags(focal=7) == Intrinsics("focal", focal=7.0)


def test_first_stage_to_run(mixed):
    r, path = mixed, Path("synthetic-mixed")
    o = r.options
    assert first_stage_to_run(None, None, path, o) == "input"
    assert first_stage_to_run(r, path, Path("elsewhere"), o) == "input"
    assert first_stage_to_run(r, path, path, replace(o, frontend=replace(o.frontend, overlap=3))) == "input"
    assert first_stage_to_run(r, path, path, o) is None  # nothing changed: nothing to run (issue 18 item 10)
    assert first_stage_to_run(r, path, path, replace(o, frontend=replace(o.frontend, threads=7))) is None
    assert first_stage_to_run(r, path, path, replace(o, refine_focal="off")) == "refine"
    cov = replace(o.solver.cover, epipole_threshold=0.05)
    assert first_stage_to_run(r, path, path, replace(o, solver=replace(o.solver, cover=cov))) == "cover"
    assert o.method == "vc" and first_stage_to_run(r, path, path, replace(o, method="r4")) == "cover"
    assert first_stage_to_run(r, path, path, replace(o, method="auto")) == "calibration"  # see below
    # the seed, and auto or not: from the calibration on, which self-calibrates a long uncalibrated input's
    # windows with the seed, and a short image set in one piece when auto runs it
    assert first_stage_to_run(r, path, path, replace(o, seed=5)) == "calibration"
    assert first_stage_to_run(r, path, path, replace(o, bundle_adjustment=True)) == "refine"


def test_project_round_trip(mixed, tmp_path):
    folder = tmp_path / "p"
    inp = tmp_path / "images"
    inp.mkdir()
    project.save_project(folder, inp, mixed.options, mixed)
    p = project.load_project(folder)
    assert p.warnings == [] and p.options == mixed.options and p.input_path == inp.resolve()
    assert_same_tree(mixed, p.result)  # every field and array, as it was
    assert not (folder / "result.pickle").exists()
    # moved together with its input, the project still finds it (relative path)
    moved = tmp_path / "moved"
    moved.mkdir()
    (tmp_path / "p").rename(moved / "p")
    inp.rename(moved / "images")
    assert project.load_project(moved / "p").input_path == (moved / "images").resolve()
    with pytest.raises(project.ProjectError):
        project.load_project(tmp_path)


def test_truncated_result_is_a_warning_not_a_crash(mixed, tmp_path):
    project.save_project(tmp_path / "p", None, mixed.options, mixed)
    f = tmp_path / "p" / project.RESULT_FILE
    f.write_bytes(f.read_bytes()[:100])
    p = project.load_project(tmp_path / "p")
    assert p.result is None and "could not be read" in p.warnings[0] and p.options == mixed.options


def test_opening_a_project_from_a_stranger_runs_no_code(mixed, tmp_path):
    """Issue 17 item 5: a project of format 1 (a pickled result) keeps its settings, and its pickle is never loaded."""
    import json
    import pickle

    marker = tmp_path / "ran"

    class Trap:
        def __reduce__(self):
            return (Path.touch, (marker,))

    folder = tmp_path / "p"
    project.save_project(folder, None, mixed.options, mixed)
    meta = json.loads((folder / project.PROJECT_FILE).read_text())
    meta.update(format=1, result="result.pickle")
    (folder / project.PROJECT_FILE).write_text(json.dumps(meta))
    (folder / "result.pickle").write_bytes(pickle.dumps({"magic": "linea-result", "format": 1, "result": Trap()}))
    p = project.load_project(folder)
    assert p.result is None and p.options == mixed.options
    assert "pickle" in p.warnings[0] and "settings were kept" in p.warnings[0]
    # the same trap inside the new format's file
    meta["result"] = project.RESULT_FILE
    (folder / project.PROJECT_FILE).write_text(json.dumps(meta))
    np.savez(folder / project.RESULT_FILE, outline=np.array("{}"), a0=np.array([Trap()], dtype=object))
    p = project.load_project(folder)
    assert p.result is None and "could not be read" in p.warnings[0]
    assert not marker.exists()


def test_session_folder_is_per_input(tmp_path, monkeypatch):
    monkeypatch.setenv("LINEA_CACHE_DIR", str(tmp_path))
    a, b = project.session_folder(tmp_path / "a"), project.session_folder(tmp_path / "b")
    assert a != b and a.parent == tmp_path and a == project.session_folder(tmp_path / "a")


def test_offscreen_scene_png(mixed, tmp_path):
    """The 3D scene renders without any display (pyvista off screen), frusta and virtual cameras included."""
    from PIL import Image

    d = scene_build.scene_data(mixed)
    assert len(d.ids) == mixed.models[0].n_registered and len(d.virtual_nodes) > 0
    pts, lines = scene_build.frustum_lines(d, d.ids, 1.0)
    assert len(pts) == 5 * len(d.ids) and len(lines) == 3 * 8 * len(d.ids)
    out = scene_build.render_png(mixed, tmp_path / "scene.png", size=(480, 320), camera=int(d.ids[0]))
    a = np.asarray(Image.open(out).convert("RGB"), float)
    assert a.shape == (320, 480, 3) and a.std() > 4
    yellow = np.all(np.abs(a - [255, 225, 77]) < 40, axis=2)
    assert yellow.any()  # the selected camera is drawn in the selection colour


@pytest.mark.gui
def test_settings_panel_defaults_tooltips_and_round_trip(themed_app):
    from app.settings_panel import SettingsPanel

    s = SettingsPanel()
    o = s.options()
    d = PipelineOptions()
    assert o.method == d.method and o.bundle_adjustment == d.bundle_adjustment and o.seed == d.seed
    assert o.frontend.pairing == d.frontend.pairing and o.frontend.overlap == d.frontend.overlap
    assert o.solver.cover == d.solver.cover
    for w in s.widgets():
        assert w.toolTip().strip(), f"{type(w).__name__} has no tooltip"
    want = replace(d, method="r4", intrinsics=Intrinsics("focal", focal=650.0), bundle_adjustment=False, seed=4,
                   frontend=replace(d.frontend, pairing="exhaustive", overlap=4, threads=2),
                   solver=replace(d.solver, cover=replace(d.solver.cover, angle_cos_threshold=0.99,
                                                                  epipole_threshold=0.05)))
    s.set_options(want)
    assert s.options() == want
    s.calibration.setCurrentIndex(s.calibration.findData("none"))
    assert s.options().intrinsics == Intrinsics("none")
    assert "≈ 8.1°" in s.angle_deg.text()


def test_focal_summary_says_where_the_focal_length_came_from():
    from app.main_window import focal_summary

    report = {"calibration_source": "EXIF focal length", "models": [
        {"focal_px_median": 2990.9, "focal_prior_px": 2865.6, "focal_refined_in_ba": True},
        {"focal_px_median": 707.0}, {}]}
    assert focal_summary(report) == ("2991 px (refined in BA from EXIF focal length, 2866 px); 707 px (self-calibrated)")
    assert focal_summary({"calibration_source": "none", "models": [{}]}) == "none (projective result)"


def test_short_names_number_images_that_are_numbered_alike():
    from app.views.graph_view import short_names

    assert short_names(["000000.png", "000007.png", "000012.png"]) == ["0", "7", "12"]
    assert short_names(["cam0000", "cam0001", "cam0015"]) == ["0", "1", "15"]
    assert short_names(["IMG_1234.JPG", "IMG_1299.JPG"]) == ["1234", "1299"]
    assert short_names(["door.jpg", "window.jpg"]) == ["door", "window"]
    assert short_names(["a_very_long_file_name.jpg", "b1.jpg"]) == ["…file_name", "b1"]
