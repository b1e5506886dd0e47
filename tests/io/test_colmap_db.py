"""COLMAP databases: round trip, COLMAP's conventions, GLOMAP on a written database, and bad databases."""

import shutil
import sqlite3
import subprocess
from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from core.errors import InputError
from core.frontend.database import read_database
from core.io.colmap_db import write_database
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


@pytest.fixture(scope="module")
def scene():
    return make_scene(SceneOptions(layout="random", n_cameras=6, n_points=300, seed=3))


@pytest.fixture(scope="module")
def calibrated(scene):
    return measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=True))


@pytest.fixture(scope="module")
def uncalibrated(scene):
    return measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=False))


def _same_up_to_sign(a, b, tol=1e-9):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return min(np.abs(a - b).max(), np.abs(a + b).max()) < tol


def _epipolar(F, xi, xj):
    """|x_i^T F x_j| over the norm of the line F x_j: pixels."""
    l = np.c_[xj, np.ones(len(xj))] @ F.T
    return np.abs(np.sum(np.c_[xi, np.ones(len(xi))] * l, axis=1)) / np.hypot(l[:, 0], l[:, 1])


def test_calibrated_round_trip(tmp_path, calibrated):
    g = calibrated
    write_database(g, tmp_path / "g.db")
    r = read_database(tmp_path / "g.db")
    assert r.names == g.names and r.calibrated and r.info["verified_by"] == "database"
    np.testing.assert_allclose(r.K, g.K)
    np.testing.assert_array_equal(r.pairs, g.pairs)
    for p in range(len(g.pairs)):
        np.testing.assert_array_equal(r.inliers[p], g.inliers[p])
        np.testing.assert_array_equal(r.putative[p], g.putative[p])
        assert _same_up_to_sign(r.F[p], g.F[p], 1e-6) and _same_up_to_sign(r.E[p], g.E[p])
    for a, b in zip(r.keypoints, g.keypoints):
        np.testing.assert_allclose(a, b, atol=1e-4)  # float32 storage


def test_colmap_sees_its_own_conventions(tmp_path, calibrated):
    """In the file, F and E obey x2^T F x1 = 0 in COLMAP pixels (+0.5), and the relative pose is set."""
    g = calibrated
    write_database(g, tmp_path / "g.db")
    db = pycolmap.Database.open(str(tmp_path / "g.db"))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        assert len(cams) == 1 and cams[1].model_name == "PINHOLE" and cams[1].has_prior_focal_length
        for p in range(len(g.pairs)):
            i, j = (int(v) for v in g.pairs[p])
            tvg = db.read_two_view_geometry(i + 1, j + 1)
            assert tvg.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            m = tvg.inlier_matches
            x1, x2 = db.read_keypoints(i + 1)[m[:, 0], :2], db.read_keypoints(j + 1)[m[:, 1], :2]
            assert np.median(_epipolar(tvg.F.T, x1.astype(float), x2.astype(float))) < 1.0
            n1, n2 = cams[1].cam_from_img(x1.astype(float)), cams[1].cam_from_img(x2.astype(float))
            res = np.abs(np.sum(np.c_[n2, np.ones(len(n2))] * (np.c_[n1, np.ones(len(n1))] @ tvg.E.T), axis=1))
            assert np.median(res) < 1e-3
            R = tvg.cam2_from_cam1.rotation.matrix()
            assert np.linalg.det(R) == pytest.approx(1.0)
    finally:
        db.close()


def test_uncalibrated_round_trip_guesses_an_untrusted_focal(tmp_path, uncalibrated, scene):
    g = uncalibrated
    write_database(g, tmp_path / "u.db")
    db = pycolmap.Database.open(str(tmp_path / "u.db"))
    cam = db.read_all_cameras()[0]
    db.close()
    assert cam.model_name == "SIMPLE_RADIAL" and not cam.has_prior_focal_length
    assert cam.params[0] == pytest.approx(1.2 * 1024)
    r = read_database(tmp_path / "u.db")
    assert not r.calibrated and r.K is None and r.E is None
    for p in range(len(g.pairs)):
        assert _same_up_to_sign(r.F[p], g.F[p], 1e-6)
    # forcing calibration re-fits E on the stored inliers with the given K
    rc = read_database(tmp_path / "u.db", K=scene.K)
    assert rc.calibrated and rc.info["verified_by"] == "database+linea" and len(rc.pairs) >= len(g.pairs) - 1


def test_matches_without_geometry_are_verified_by_linea(tmp_path, calibrated):
    g = calibrated
    write_database(g, tmp_path / "m.db")
    db = pycolmap.Database.open(str(tmp_path / "m.db"))
    db.clear_two_view_geometries()
    db.close()
    r = read_database(tmp_path / "m.db", threshold_px=1.0)
    assert r.info["verified_by"] == "linea" and r.calibrated
    np.testing.assert_array_equal(r.pairs, g.pairs)
    for p in range(len(g.pairs)):
        xi, xj = r.inlier_points(p)
        assert np.median(_epipolar(r.F[p], xi, xj)) < 1.0
        overlap = len(set(map(tuple, r.inliers[p])) & set(map(tuple, g.inliers[p]))) / len(g.inliers[p])
        assert overlap > 0.8  # another RANSAC run on the same matches


def test_name_order_that_reverses_ids_keeps_the_convention(tmp_path, uncalibrated):
    g = uncalibrated
    g = replace(g, names=[f"frame{10 - k}.png" for k in range(g.n_images)])  # ids ascending, names descending
    write_database(g, tmp_path / "r.db")
    r = read_database(tmp_path / "r.db")
    assert r.names == sorted(g.names, key=lambda s: int(s[5:-4]))
    assert np.all(r.pairs[:, 0] < r.pairs[:, 1]) and len(r.pairs) == len(g.pairs)
    for p in range(len(r.pairs)):
        xi, xj = r.inlier_points(p)
        assert np.median(_epipolar(r.F[p], xi, xj)) < 1.0


def test_glomap_runs_on_a_written_database_without_pixels(tmp_path, calibrated):
    write_database(calibrated, tmp_path / "g.db")
    (tmp_path / "images").mkdir()  # empty: GLOMAP only warns that it cannot read colours
    (tmp_path / "out").mkdir()
    recs = pycolmap.global_mapping(str(tmp_path / "g.db"), str(tmp_path / "images"), str(tmp_path / "out"),
                                   pycolmap.GlobalPipelineOptions())
    assert len(recs) >= 1
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() == calibrated.n_images
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1.5


def test_distorted_cameras_give_undistorted_keypoints(tmp_path, uncalibrated):
    g = uncalibrated
    write_database(g, tmp_path / "d.db")
    con = sqlite3.connect(tmp_path / "d.db")
    params = np.array([1228.8, 512.0, 384.0, 0.05])
    con.execute("UPDATE cameras SET params = ?", (params.tobytes(),))
    con.commit()
    con.close()
    r = read_database(tmp_path / "d.db", threshold_px=3.0)
    cam = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=1024, height=768, params=params)
    u = cam.cam_from_img(g.keypoints[0].astype(np.float32).astype(float) + 0.5)
    np.testing.assert_allclose(r.keypoints[0], u * 1228.8 + [511.5, 383.5], atol=1e-6)
    assert r.info["verified_by"] == "database+linea"  # F re-fitted on the undistorted inliers
    assert len(r.pairs) >= len(g.pairs) - 2


def test_bad_databases_are_input_errors(tmp_path, calibrated):
    with pytest.raises(InputError, match="not found"):
        read_database(tmp_path / "none.db")
    (tmp_path / "text.db").write_text("this is not sqlite " * 100)
    with pytest.raises(InputError, match="not a COLMAP database"):
        read_database(tmp_path / "text.db")
    con = sqlite3.connect(tmp_path / "other.db")
    con.execute("CREATE TABLE images (image_id INTEGER)")
    con.close()
    with pytest.raises(InputError, match="missing: cameras, keypoints"):
        read_database(tmp_path / "other.db")

    write_database(calibrated, tmp_path / "g.db")
    nokp = tmp_path / "nokp.db"
    nokp.write_bytes((tmp_path / "g.db").read_bytes())
    con = sqlite3.connect(nokp)
    con.execute("DELETE FROM keypoints")
    con.commit()
    con.close()
    with pytest.raises(InputError, match="no keypoints"):
        read_database(nokp)

    for sql, message in [("UPDATE keypoints SET image_id = 99 WHERE image_id = 1", "image id 99"),
                         ("UPDATE images SET camera_id = 7 WHERE image_id = 2", "camera id"),
                         ("DELETE FROM matches; DELETE FROM two_view_geometries", "no matches"),
                         (f"UPDATE two_view_geometries SET pair_id = {99 * 2147483647 + 100} WHERE pair_id = "
                          "(SELECT MIN(pair_id) FROM two_view_geometries)", "image ids \\(99, 100\\)")]:
        bad = tmp_path / "bad.db"
        bad.write_bytes((tmp_path / "g.db").read_bytes())
        con = sqlite3.connect(bad)
        con.executescript(sql)
        con.commit()
        con.close()
        with pytest.raises(InputError, match=message):
            read_database(bad)
    # inlier indices past the end of the keypoints
    bad = tmp_path / "idx.db"
    bad.write_bytes((tmp_path / "g.db").read_bytes())
    con = sqlite3.connect(bad)
    pid, rows = con.execute("SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0").fetchone()
    con.execute("UPDATE two_view_geometries SET data = ? WHERE pair_id = ?",
                (np.full((rows, 2), 10 ** 6, np.uint32).tobytes(), pid))
    con.commit()
    con.close()
    with pytest.raises(InputError, match="index keypoints that do not exist"):
        read_database(bad)


@pytest.mark.skipif(shutil.which("colmap") is None, reason="COLMAP command line (Debian colmap 3.8) not installed")
def test_colmap_3_8_mapper_reads_a_written_database(tmp_path, calibrated):
    write_database(calibrated, tmp_path / "g.db")
    (tmp_path / "images").mkdir()
    (tmp_path / "out").mkdir()
    r = subprocess.run(["colmap", "mapper", "--database_path", str(tmp_path / "g.db"), "--image_path", str(tmp_path / "images"),
                        "--output_path", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "0"))
    assert rec.num_reg_images() == calibrated.n_images
    # and the same file still reads in pycolmap 4 and in Linea
    assert read_database(tmp_path / "g.db").n_images == calibrated.n_images
