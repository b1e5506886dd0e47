"""Each `linea benchmark` subcommand runs end to end on a tiny input and writes what it promises.

These are smoke tests, not benchmarks: one size, one short sub-sequence, one repeat.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import data_path


def bench(*args, expect: int = 0):
    """stdout of `linea benchmark ARGS` (stderr where it should fail, with exit code `expect`)."""
    p = subprocess.run([sys.executable, "-m", "core.cli", "benchmark", *map(str, args)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == expect, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    return p.stdout if expect == 0 else p.stderr


def test_averaging(tmp_path):
    out = bench("averaging", "--sizes", 20, "--methods", "r4", "--repeats", 1, "--json", tmp_path / "a.json")
    rows = json.loads((tmp_path / "a.json").read_text())
    assert [(r["n"], r["method"], r["calibrated"]) for r in rows] == [(20, "r4", True), (20, "r4", False)]
    assert rows[0]["mean_position_error_m"] < 0.05 and rows[1]["mean_reprojection_error_px"] < 5.0
    for r in rows:  # the total covers all of recovery, the models' centres and points included
        t = r["time_s"]
        assert r["averaging_and_recovery_s"] == pytest.approx(t["virtual"] + t["admm"] + t["recovery"])
        assert t["recovery"] == pytest.approx(t["triplets"] + t["stitching"] + t["models"])
    assert "| calibrated | r4 | 20 |" in out and "| uncalibrated | r4 | 20 |" in out and "importing the solver" in out


@pytest.mark.slow
def test_synthetic_with_glomap(tmp_path):
    out = bench("synthetic", "--scenes", "kitti", "--sizes", 20, "--repeats", 1, "--out", tmp_path)
    r = json.loads((tmp_path / "results.json").read_text())
    methods = [row["method"] for row in r["scenes"]["kitti"]["rows"]]
    assert methods == ["Linea VC", "Linea R4", "Linea GESFM", "GLOMAP", "Theia"]
    assert [row["method"] for row in r["scaling"]] == ["Linea VC", "GLOMAP"]
    assert (tmp_path / "scaling_time.png").stat().st_size > 1000
    assert "err / GLOMAP" in out


@pytest.mark.slow
def test_kitti_one_short_subsequence(tmp_path):
    bench("kitti", data_path("kitti06_frames000-050"), "--sizes", 5, "--max-subsequences", 1, "--repeats", 1,
          "--out", tmp_path)
    text = (tmp_path / "results.json").read_text()
    for method in ("Linea VC", "Linea R4", "GLOMAP", "COLMAP incremental", "Theia"):
        assert method in text


def test_tracks_house(tmp_path):
    out = bench("tracks", data_path("gpsfm_tracks", "House.mat"), "--repeats", 1, "--out", tmp_path)
    rows = json.loads((tmp_path / "results.json").read_text())
    assert {r["method"] for r in rows} >= {"Linea VC", "Linea GPSFM"}
    assert all(r["dataset"] == "House" and r["paper_px"] == 0.34 for r in rows)
    assert "| House |" in out


@pytest.mark.slow
def test_scale_images_and_tracks(tmp_path):
    out = bench("scale", "--images", 8, "--cameras", 30, 45, "--threads", 1, "--out", tmp_path)
    r = json.loads((tmp_path / "results.json").read_text())
    assert [row["input"] for row in r["rows"]] == ["image folder", "tracks", "tracks"]
    image_row = r["rows"][0]
    assert image_row["registered_fraction"] == 1.0 and image_row["features_s"] > 0 and image_row["peak_mb"] > 50
    assert set(r["growth_exponents"]) <= {"cover", "averaging", "recovery", "bundle_adjustment"}
    assert "growth exponent" in out
    assert r["complete"] and not list(tmp_path.glob("*.part"))  # each row was written as it came, then the whole


def test_ablation_runs_every_configuration(tmp_path):
    out = bench("ablation", "--scenes", "line", "--seeds", 0, "--cameras", 8, "--no-ba", "--out", tmp_path)
    r = json.loads((tmp_path / "results.json").read_text())
    cal = [row["configuration"] for row in r["calibrated"]]
    assert len(cal) == 24 and "VC, no virtual cameras, refine none" in cal and "GESFM, refine tracks" in cal
    assert "VC, eq. 8, refine none" in cal and "GESFM, eq. 8, refine none" in cal
    assert "VC, collinear triplets averaged, refine none" in cal
    assert [row["configuration"] for row in r["uncalibrated"]] == ["R4", "VC", "VC, no virtual cameras",
                                                                    "measured tensors, not averaged",
                                                                    "VC, collinear triplets not averaged", "GPSFM"]
    vc = {row["configuration"]: row for row in r["calibrated"]}
    assert vc["VC, refine none"]["runs"] == 1 and vc["VC, refine none"]["cameras_from"] == "stitched"
    assert "position_error" not in vc["VC, refine tracks"]  # --no-ba: no after-BA figures
    # each configuration with virtual cameras against itself without them, on the same seeds
    assert vc["VC, refine none"]["position_error_before_ba_lower_with_virtual"].endswith(", of 1")
    assert "position_error_before_ba_lower_with_virtual" not in vc["VC, no virtual cameras, refine none"]
    assert "position_error_before_ba_lower_with_virtual" not in vc["R4, refine none"]
    assert "position_error_before_ba_lower_with_virtual" not in vc["measured tensors, not averaged, refine none"]
    assert vc["VC, collinear triplets averaged, refine none"]["position_error_before_ba_lower_with_virtual"].endswith(", of 1")
    uncal = {row["configuration"]: row for row in r["uncalibrated"]}
    assert uncal["VC"]["reprojection_px_before_ba_lower_with_virtual"].endswith(", of 1")
    assert vc["VC, refine tracks"]["position_error_before_ba_lower_with_virtual"] == "0 lower, 0 higher, of 1"
    assert (tmp_path / "ablation.png").stat().st_size > 1000
    assert "| line (synthetic) | VC, refine tracks |" in out


def test_auto_against_vc_and_r4(tmp_path):
    out = bench("auto", "--windows", "00:0:12", "--seeds", 0, "--threads", 1, "--out", tmp_path)
    r = json.loads((tmp_path / "results.json").read_text())
    assert [row["method"] for row in r["rows"]] == ["auto", "vc", "r4"] and r["calibrated"]
    auto, vc = r["rows"][0], r["rows"][1]
    assert auto["auto_pick"] == "vc" and auto["position_error_before_ba"] == vc["position_error_before_ba"]
    assert "| 00:0:12 | auto (vc) |" in out


def test_auto_with_chosen_methods_and_ba_from_the_true_cameras(tmp_path):
    bench("auto", "--windows", "00:0:12", "--seeds", 0, "--methods", "vc", "--ba", "--ba-from-truth", "--threads", 1,
          "--out", tmp_path)
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [row["method"] for row in rows] == ["vc", "BA from the true cameras"]
    assert all(row["registered_fraction"] == 1.0 and row["position_error"] < 0.05 for row in rows)


def test_auto_refuses_a_window_past_the_sequence():
    p = subprocess.run([sys.executable, "-m", "core.cli", "benchmark", "auto", "--windows", "06:1090:300"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "sequence 06 has 1101 poses" in p.stderr and "Traceback" not in p.stderr


def test_photos_temple_ring_against_pycolmaps_own_pipeline(tmp_path):
    out = bench("photos", data_path("middlebury_temple_ring"), "--data", "", "--features", "opencv", "--threads", 1,
                "--out", tmp_path)
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [r["method"].split(" ")[0] for r in rows] == ["Linea", "GLOMAP"] and "OpenCV SIFT" in rows[0]["method"]
    for r in rows:
        assert r["set"] == "middlebury_temple_ring" and r["reference"].endswith("templeSR_par.txt")
        assert r["registered"] >= 3 and r["observations"] >= 2 * r["points"] > 0
        assert np.isfinite(r["position_error_spacing"]) and np.isfinite(r["rotation_error_deg"])
    assert rows[0]["rotation_error_deg"] < 5  # the conventions agree (GLOMAP's own result varies from run to run)
    assert "| middlebury_temple_ring | GLOMAP (pycolmap) |" in out


def test_photos_refuses_a_folder_that_does_not_exist(tmp_path):
    p = subprocess.run([sys.executable, "-m", "core.cli", "benchmark", "photos", str(tmp_path / "nope"), "--data", ""],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "not a folder" in p.stderr and "Traceback" not in p.stderr


def test_a_ratio_to_a_peer_leaves_out_what_either_side_failed():
    """Issue 19 item 4: a mean over sub-sequences the peer failed is not set against its mean over the rest."""
    from core.benchmark.common import ratio_where_both_succeeded

    linea = [{"position_error": 1.0, "seconds": 2.0}, {"position_error": 3.0, "seconds": 4.0}, {"error": "failed"}]
    peer = [{"position_error": 2.0, "seconds": 1.0}, {"error": "no model", "seconds": 9.0},
            {"position_error": 5.0, "seconds": 1.0}]
    assert ratio_where_both_succeeded(linea, peer, "position_error") == (0.5, 1)
    assert ratio_where_both_succeeded(linea, peer, "seconds", "position_error") == (2.0, 1)
    assert np.isnan(ratio_where_both_succeeded(linea[2:], peer[2:], "position_error")[0])


def test_a_scale_scene_that_fails_is_a_row_with_where_it_failed(monkeypatch):
    """An uncalibrated scene whose self-calibration fails must not end the sweep: its row says where and why."""
    from types import SimpleNamespace

    import core.pipeline
    from core.benchmark import scale
    from core.errors import ReconstructionError

    def fails_in_bundle_adjustment(*args, on_stage=None, **kwargs):
        for stage in ("cover", "averaging", "recovery", "bundle_adjustment"):
            on_stage(SimpleNamespace(kind="started", stage=stage))
        raise ReconstructionError("nothing was reconstructed")

    monkeypatch.setattr(core.pipeline, "run", fails_in_bundle_adjustment)
    row = scale.run_tracks(12, seed=0, method="r4", threads=1, calibrated=False)
    assert row["input"] == "tracks, uncalibrated" and row["registered_fraction"] == 0.0
    assert row["failed_in"] == "bundle_adjustment" and "nothing was reconstructed" in row["error"]
    assert row["peak_mb"] > 50 and np.isfinite(row["total_s"])


def test_ba_from_the_true_cameras_stays_near_them():
    """The reference row of `linea benchmark auto --ba-from-truth`: BA started at the truth, on the input's
    tracks (0.5 px noise, 10 % outlier matches), ends within a small fraction of the 1.3 m spacing."""
    from core.benchmark.auto import window_input
    from core.benchmark.common import ba_from_truth
    from core.pipeline import PipelineOptions

    scene, inputs = window_input("00:0:20", seed=0, calibrated=True, threads=1)
    row = ba_from_truth(inputs, PipelineOptions(seed=0), (scene.R, scene.C))
    assert row["registered_fraction"] == 1.0
    assert row["position_error"] < 0.01 and row["rotation_error_deg"] < 0.05
    assert 0.4 < row["reprojection_px"] < 0.9  # the noise's level: neither exact nor off


def test_defaults_sweeps_each_constant_on_data_that_did_not_choose_it(tmp_path):
    """One setting changed at a time, against the defaults on the same input: the summary gives each
    setting's ratio to the defaults, and the margin of the centre re-solves below the shape bound."""
    data = data_path("gpsfm_tracks").parent
    out = bench("defaults", "--windows", "07:275:10", "--tracks", "Corridor", "--data", data / "none",
                "--seeds", 0, "--out", tmp_path, expect=1)
    assert "track file not found" in out and "Corridor.mat" in out  # at once, before any run
    data_dir = tmp_path / "data"
    (data_dir / "gpsfm_tracks").mkdir(parents=True)
    (data_dir / "gpsfm_tracks" / "Corridor.mat").symlink_to(data / "gpsfm_tracks" / "Corridor.mat")
    out = bench("defaults", "--windows", "07:275:10", "--tracks", "Corridor", "--data", data_dir, "--seeds", 0,
                "--out", tmp_path)
    r = json.loads((tmp_path / "results.json").read_text())
    cal = {x["setting"]: x for x in r["runs"] if x["kind"] == "calibrated"}
    uncal = {x["setting"]: x for x in r["runs"] if x["kind"] == "uncalibrated"}
    assert set(cal) == {"defaults", "data_weight = 0.003", "data_weight = 0.03", "tolerance = 0.0001",
                        "tolerance = 1e-06", "n_trees_e = 2", "n_trees_e = 5", "max_error = 0.01", "max_error = 0.04"}
    assert set(uncal) == set(cal) - {"n_trees_e = 2", "n_trees_e = 5"}  # an essential cover's trees: calibrated only
    d = cal["defaults"]
    assert d["default"]["position_error"] < 0.05 and "position_error" not in d["paper_chain"]  # its chain: no BA
    assert d["paper_chain"]["cameras_from"] == "stitched" and d["default"]["cameras_from"] in ("tracks", "bata rounds")
    assert 1.0 <= max(d["default"]["resolve_shape_change"].values()) < 3.0
    assert uncal["defaults"]["default"]["reprojection_px_all"] < 1.0
    tables = (tmp_path / "tables.md").read_text()
    assert "| data_weight = 0.003 | 1 | 0 |" in tables and "kept (largest change" in tables
    assert r["chosen_on"]["max_error"] == "House (track file)"
