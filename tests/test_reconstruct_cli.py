"""`linea reconstruct` end to end on real data, and its answers to bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.cli import main
from core.evaluate import pose_errors
from tests.conftest import data_path

KITTI = "kitti06_frames000-050"


def kitti_frames(tmp: Path, frames=range(10)) -> Path:
    src = data_path(KITTI)
    folder = tmp / "frames"
    folder.mkdir()
    for i in frames:
        shutil.copy(src / "image_l" / f"{i:06d}.png", folder)
    return folder


def kitti_truth(names):
    poses = np.loadtxt(data_path(KITTI, "poses.txt")).reshape(-1, 3, 4)
    idx = [int(Path(n).stem) for n in names]
    return np.swapaxes(poses[idx, :, :3], 1, 2), poses[idx, :, 3]


def run(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def kitti_runs(tmp_path_factory):
    """VC and R4 on KITTI 06 frames 0-9, calibrated; R4 reuses VC's feature cache."""
    tmp = tmp_path_factory.mktemp("kitti")
    frames = kitti_frames(tmp)
    calib = data_path(KITTI, "calib.txt")
    out = {}
    assert run("reconstruct", frames, "--out", tmp / "vc", "--method", "vc", "--calibration", calib, "-q") == 0
    shutil.copytree(tmp / "vc", tmp / "r4")
    assert run("reconstruct", frames, "--out", tmp / "r4", "--method", "r4", "--calibration", calib, "-q", "--overwrite") == 0
    for m in ("vc", "r4"):
        out[m] = tmp / m
    return out


@pytest.mark.slow
@pytest.mark.parametrize("method", ["vc", "r4"])
def test_kitti_calibrated_registers_all_and_is_accurate(kitti_runs, method):
    out = kitti_runs[method]
    report = json.loads((out / "report.json").read_text())
    cams = json.loads((out / "cameras.json").read_text())
    assert report["method"] == method and report["calibrated"] is True
    assert report["n_images"] == report["n_registered"] == len(cams) == 10
    for key in ("features", "matching", "cover", "averaging", "recovery", "bundle_adjustment", "total"):
        assert report["timings_s"][key] >= 0
    pairs = report["pairs"]  # sequential pairing, overlap 10: every one of the 45 pairs of 10 frames is tried
    assert pairs["tried"] == 45 and pairs["tried"] == pairs["verified"] + pairs["not_verified"]
    assert pairs["used"] == pairs["verified"] - pairs["no_baseline"] == report["n_pairs"]
    assert report["refine"] == "tracks" and report["models"][0]["cameras_from"] in ("stitched", "tracks", "bata rounds")
    if method == "vc":  # both re-solves ran and were measured against the triplets' shapes (R4's are not)
        assert set(report["models"][0]["resolve_shape_change"]) == {"tracks", "bata rounds"}
        assert all(1.0 <= c < 3.0 for c in report["models"][0]["resolve_shape_change"].values())
    Rg, Cg = kitti_truth([c["name"] for c in cams])
    R = np.array([c["R"] for c in cams])
    after = pose_errors(R, np.array([c["center"] for c in cams]), np.ones(10, bool), Rg, Cg)
    before = pose_errors(R, np.array([c["center_before_ba"] for c in cams]), np.ones(10, bool), Rg, Cg)
    assert after.mean_position < 0.05  # measured 0.021 m for both (KITTI's own poses are good to ~0.3 deg)
    assert before.mean_position < 0.1  # measured 0.031 (vc) and 0.030 (r4)
    assert_reprojection(report, 0.5)  # measured 0.21 px over the inliers
    # the exports open in the tools users take them to
    import pycolmap
    import pyvista

    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 10 and rec.num_points3D() > 1000
    cloud = pyvista.read(str(out / "points.ply"))
    assert cloud.n_points == rec.num_points3D()
    assert "RGB" in cloud.array_names or "red" in cloud.array_names


@pytest.mark.slow
def test_second_run_reuses_the_cached_features(kitti_runs):
    r4 = json.loads((kitti_runs["r4"] / "report.json").read_text())
    vc = json.loads((kitti_runs["vc"] / "report.json").read_text())
    assert r4["timings_s"]["features"] + r4["timings_s"]["matching"] < 0.25 * (vc["timings_s"]["features"] + vc["timings_s"]["matching"])
    assert (kitti_runs["r4"] / "database.db").exists()


@pytest.mark.slow
def test_the_papers_chain_alone_without_virtual_cameras(kitti_runs, tmp_path):
    out = tmp_path / "chain"
    shutil.copytree(kitti_runs["vc"], out)  # its feature cache
    assert run("reconstruct", kitti_frames(tmp_path), "--out", out, "--method", "vc", "--refine", "none",
               "--no-virtual-cameras", "--calibration", data_path(KITTI, "calib.txt"), "-q", "--overwrite") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["refine"] == "none" and report["virtual_cameras_enabled"] is False
    assert report["triplets"]["virtual_cameras"] == 0 and report["n_registered"] == 10
    assert report["models"][0]["cameras_from"] == "stitched"  # nothing re-solved the stitched cameras
    assert report["models"][0]["resolve_shape_change"] == {}
    default = json.loads((kitti_runs["vc"] / "report.json").read_text())  # calibrated, refine tracks: "auto" skips them
    assert default["virtual_cameras"] == "auto" and default["virtual_cameras_enabled"] is False
    assert default["triplets"]["virtual_cameras"] == 0


# ---------------------------------------------------------------------------
# bad input: one clear line, a non-zero exit, no traceback, no output folder


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "core.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def assert_reprojection(report: dict, inlier_px: float):
    """The headline error counts every observation (EVALUATION.md); the inliers' stands beside it, with what
    the cleaning removed, and the counts add up."""
    r = report["reprojection"]
    assert r["inliers"]["mean_px"] < inlier_px and r["all_observations"]["median_px"] < inlier_px
    assert report["mean_reprojection_error_px"] == r["all_observations"]["mean_px"] >= r["inliers"]["mean_px"]
    assert r["all_observations"]["observations"] + r["all_observations"]["unprojectable"] \
        == r["inliers"]["observations"] + r["removed"]["observations"]


def assert_clean_failure(proc, out: Path, code: int, words: str):
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    last = [l for l in proc.stderr.strip().splitlines() if l.startswith("linea:")]
    assert last and words in last[-1].lower(), proc.stderr
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}*")) and not list(out.parent.glob(".linea-*"))


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_clean_failure(cli("reconstruct", tmp_path / "empty", "--out", tmp_path / "o"), tmp_path / "o", 2, "no readable")


def test_fewer_than_three_images(tmp_path):
    folder = kitti_frames(tmp_path, range(2))
    assert_clean_failure(cli("reconstruct", folder, "--out", tmp_path / "o"), tmp_path / "o", 2, "at least 3")


def test_corrupt_images_are_skipped_with_a_warning_that_names_them(tmp_path):
    folder = kitti_frames(tmp_path, range(3))
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    (folder / "empty.jpg").write_bytes(b"")
    (folder / "photo.heic").write_bytes(b"a format Linea does not read")
    (folder / "notes.txt").write_text("hello")  # a companion file: no warning (-q shows warnings only)
    p = cli("reconstruct", folder, "--out", tmp_path / "o", "--calibration", data_path(KITTI, "calib.txt"), "--no-ba", "-q")
    assert "broken.png" in p.stderr and "empty.jpg" in p.stderr and "photo.heic" in p.stderr
    assert "notes.txt" not in p.stderr
    assert p.returncode in (0, 3), p.stderr  # 3 frames may or may not be enough to reconstruct
    assert "Traceback" not in p.stderr


def test_malformed_calibration(tmp_path):
    folder = kitti_frames(tmp_path, range(3))
    bad = tmp_path / "K.txt"
    bad.write_text("700 0 600\n0 seven 180\n0 0 1\n")
    assert_clean_failure(cli("reconstruct", folder, "--out", tmp_path / "o", "--calibration", bad), tmp_path / "o", 2, "k.txt")


def test_track_file_without_M(tmp_path):
    from scipy.io import savemat

    f = tmp_path / "bad.mat"
    savemat(f, {"FN": np.zeros((9, 9))})
    assert_clean_failure(cli("reconstruct", f, "--out", tmp_path / "o"), tmp_path / "o", 2, "m")


def test_database_without_keypoints(tmp_path):
    import pycolmap

    db = tmp_path / "empty.db"
    pycolmap.Database.open(str(db)).close()
    assert_clean_failure(cli("reconstruct", db, "--out", tmp_path / "o"), tmp_path / "o", 2, "")


def test_existing_output_is_not_overwritten(tmp_path):
    folder = kitti_frames(tmp_path, range(3))
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    p = cli("reconstruct", folder, "--out", out)
    assert p.returncode == 2 and "--overwrite" in p.stderr and "Traceback" not in p.stderr
    assert (out / "keep.txt").read_text() == "mine"


def test_unknown_input_type(tmp_path):
    f = tmp_path / "model.obj"
    f.write_text("v 0 0 0\n")
    assert_clean_failure(cli("reconstruct", f, "--out", tmp_path / "o"), tmp_path / "o", 2, "not an image folder")


def centres_from_P(P: np.ndarray) -> np.ndarray:
    return np.stack([np.linalg.svd(p)[2][-1, :3] / np.linalg.svd(p)[2][-1, 3] for p in P])


@pytest.mark.slow
@pytest.mark.parametrize("frames,focal_tol", [(range(10), 0.08), (range(0, 50, 5), 0.08)])
def test_kitti_uncalibrated_self_calibrates(tmp_path, frames, focal_tol):
    """Calibration withheld: every camera registered, focal near KITTI's 707.09 px.

    Both stretches are close to a critical motion (forward, with 0.6 and 1.3
    degrees of rotation in all), where the focal length is weakly determined:
    the self-calibration itself puts its relative standard deviation at 3.4 to
    4.6 %, and a handful of tracks more or less moves the result by as much
    (every fifth frame: 735.0 px with the tracks of inconsistent components
    rejected whole, 755.7 px, 6.9 % off, with their triangle-closing matches
    kept; frames 0-9: 676.2 px, 4.4 % off). The bounds are about two of those
    deviations. Since the two-view refinement sees every match near RANSAC's
    model, every fifth frame gives 708.5 px, and 730.7 px under
    OPENBLAS_CORETYPE=Prescott: the gpsfm ADMM stops at its iteration cap
    there, so its tensors differ at 1e-6 between the kernels. Its algebraic
    upgrade then gave 0.3 or 59 px, and only the first went on to the focal
    search (the second failed the run) until an algebraic focal length out of
    range was sent to the search too. On an AMD EPYC machine (AVX2, whose
    SIFT keypoints differ in their last digits) one of every fifth frame's
    105 candidate triplets came out in general position, auto picked VC, and
    its self-calibration failed (50 px); auto now measures one line when most
    triplets are collinear, and picks R4 (baselines within 1.4 deg).
    """
    folder = kitti_frames(tmp_path, frames)
    out = tmp_path / "unc"
    assert run("reconstruct", folder, "--out", out, "--uncalibrated", "-q") == 0
    report = json.loads((out / "report.json").read_text())
    cams = json.loads((out / "cameras.json").read_text())
    assert report["calibrated"] is True and report["n_registered"] == 10  # self-calibrated, then calibrated
    assert report["calibration_source"].startswith("self-calibrated in one piece")
    f = report["models"][0]["focal_px_median"]
    assert abs(f / 707.0912 - 1) < focal_tol
    assert_reprojection(report, 0.5)  # measured 0.20-0.21 px over the inliers
    Rg, Cg = kitti_truth([c["name"] for c in cams])
    P = np.array([c["P"] for c in cams])
    K = np.array([c["K"] for c in cams])
    M = np.linalg.solve(K, P)
    R = M[:, :, :3] / np.cbrt(np.linalg.det(M[:, :, :3]))[:, None, None]
    e = pose_errors(R, centres_from_P(P), np.ones(10, bool), Rg, Cg)
    path = np.linalg.norm(np.diff(Cg, axis=0), axis=1).sum()
    assert e.mean_position < 0.015 * path  # measured 0.045 m of 10.7 m (0.42 %) and 0.36 m of 54 m (0.66 %)
    import pycolmap

    assert pycolmap.Reconstruction(str(out / "sparse")).num_reg_images() == 10


@pytest.mark.slow
@pytest.mark.parametrize("name,paper", [("House", 0.34), ("Corridor", 0.26)])
def test_track_files_match_the_paper_within_10_percent(tmp_path, name, paper):
    out = tmp_path / name
    assert run("reconstruct", data_path("gpsfm_tracks", f"{name}.mat"), "--out", out, "--method", "vc", "-q") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n_registered"] == report["n_images"]
    err = report["models"][0]["projective_ba_error_px"]
    assert err < 1.1 * paper  # measured: House 0.351, Corridor 0.273
