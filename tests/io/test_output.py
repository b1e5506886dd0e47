"""Output folder: atomic (all or nothing), and the files of the EVALUATION.md contract."""

import json
import os
from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from io_scenes import model_from_scene
from core.errors import InputError
from core.io.output import (REPORT_KEYS, TIMING_KEYS, atomic_output_dir, build_report, write_report,
                            write_results)
from core.io.ply import read_ply


def _leftovers(parent):
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


def test_success_renames_into_place(tmp_path):
    with atomic_output_dir(tmp_path / "out") as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".out.tmp-")
        (tmp / "a.txt").write_text("x")
        assert not (tmp_path / "out").exists()
    assert (tmp_path / "out" / "a.txt").read_text() == "x" and not _leftovers(tmp_path)


@pytest.mark.parametrize("error", [RuntimeError("boom"), KeyboardInterrupt()])
def test_failure_removes_the_temporary_folder_and_keeps_the_old_output(tmp_path, error):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.txt").write_text("old")
    with pytest.raises(type(error)):
        with atomic_output_dir(tmp_path / "out", overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
            raise error
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["old.txt"] and not _leftovers(tmp_path)


def test_overwrite_replaces_and_refusal_is_an_input_error(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.txt").write_text("old")
    with pytest.raises(InputError, match="exists"):
        with atomic_output_dir(tmp_path / "out"):
            pass
    with atomic_output_dir(tmp_path / "out", overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["new.txt"] and not _leftovers(tmp_path)


def test_unwritable_parent_is_an_input_error(tmp_path):
    if os.geteuid() == 0:  # root ignores permission bits: use a file system that refuses folders
        target = "/proc/linea-test/out"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        target = ro / "out"
    with pytest.raises(InputError, match="cannot create the output folder"):
        with atomic_output_dir(target):
            pass


def _report(n=6, n_reg=6):
    return build_report("vc", True, n, n_reg, 0.4, 1.9, {"features": 1.5, "bundle_adjustment": 0.2, "total": 3.0},
                        {"total": 10, "collinear": 4, "virtual_cameras": 3}, picked="vc: 4 of 10 triplets collinear")


def test_report_has_every_key_of_the_contract(tmp_path):
    r = _report()
    write_report(tmp_path / "report.json", r)
    data = json.loads((tmp_path / "report.json").read_text())
    assert all(k in data for k in REPORT_KEYS) and all(k in data["timings_s"] for k in TIMING_KEYS)
    assert data["timings_s"]["cover"] == 0.0 and data["triplets"]["virtual_cameras"] == 3 and data["version"]
    r["mean_reprojection_error_px"] = float("nan")  # not valid JSON: written as null
    write_report(tmp_path / "report.json", r)
    assert json.loads((tmp_path / "report.json").read_text())["mean_reprojection_error_px"] is None
    del r["triplets"]
    with pytest.raises(ValueError, match="triplets"):
        write_report(tmp_path / "bad.json", r)


def test_full_output_folder(tmp_path):
    after = model_from_scene(n=6)
    reg = np.ones(6, bool)
    reg[4] = False
    after = replace(after, registered=reg)
    before = replace(after, C=after.C + 0.1, P=after.P * 2.0)
    write_results(tmp_path / "out", [after], _report(6, 5), before=[before])
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json", "points.ply", "report.json", "sparse"]
    cams = json.loads((out / "cameras.json").read_text())
    assert [c["name"] for c in cams] == [after.names[i] for i in (0, 1, 2, 3, 5)]
    c = cams[1]
    np.testing.assert_allclose(c["P"], after.P[1])
    np.testing.assert_allclose(c["P_before_ba"], before.P[1])
    np.testing.assert_allclose(c["R"], after.R[1])
    np.testing.assert_allclose(c["center"], after.C[1])
    np.testing.assert_allclose(c["center_before_ba"], before.C[1])
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 5
    pts, cols = read_ply(out / "points.ply")
    assert len(pts) == len(after.points)


def test_several_models_go_to_numbered_sparse_folders(tmp_path):
    a, b = model_from_scene(n=4, seed=1), model_from_scene(n=5, seed=2)
    write_results(tmp_path / "out", [a, b], _report(9, 9))
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).num_reg_images() == 4
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "1")).num_reg_images() == 5
    cams = json.loads((tmp_path / "out" / "cameras.json").read_text())
    assert len(cams) == 9 and {c["model"] for c in cams} == {0, 1}
