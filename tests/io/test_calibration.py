"""Calibration files: each format gives the right K, and bad files fail with a message naming them."""

import logging

import numpy as np
import pycolmap
import pytest

from core.errors import InputError
from core.io.calibration import K_from_focal, read_calibration
from io_scenes import data_path

KITTI_K = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
SIZES = np.array([[1226.0, 370.0]] * 4)


def test_kitti_bare_lines_real_file():
    K = read_calibration(data_path("kitti06_frames000-050", "calib.txt"), 4, SIZES)
    assert K.shape == (4, 3, 3)
    np.testing.assert_allclose(K[2], KITTI_K)


def test_kitti_labelled_lines(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("P0: 7.070912e+02 0 6.018873e+02 0 0 7.070912e+02 1.831104e+02 0 0 0 1 0\n"
                 "P1: 7.070912e+02 0 6.018873e+02 -3.798145e+02 0 7.070912e+02 1.831104e+02 0 0 0 1 0\n")
    np.testing.assert_allclose(read_calibration(p, 3)[0], KITTI_K)


def test_K_txt_real_file():
    K = read_calibration(data_path("strecha_herzjesu_p8", "images", "K.txt"), 8, np.array([[3072.0, 2048.0]] * 8))
    np.testing.assert_allclose(K[0], [[2759.48, 0, 1520.69], [0, 2764.16, 1006.81], [0, 0, 1]])


def test_colmap_text_models_shift_principal_point_and_warn_on_distortion(tmp_path, caplog):
    p = tmp_path / "cameras.txt"
    p.write_text("# Camera list\n1 OPENCV 1226 370 707.1 707.2 602.3873 183.6104 -0.1 0.01 0 0\n")
    with caplog.at_level(logging.WARNING):
        K = read_calibration(p, 3, SIZES[:3])
    np.testing.assert_allclose(K[1], [[707.1, 0, 601.8873], [0, 707.2, 183.1104], [0, 0, 1]])
    assert "distortion" in caplog.text
    for line, f in [("1 SIMPLE_PINHOLE 1226 370 700 613 185", (700, 700)), ("1 PINHOLE 1226 370 700 701 613 185", (700, 701)),
                    ("1 SIMPLE_RADIAL 1226 370 700 613 185 0", (700, 700)), ("1 RADIAL 1226 370 700 613 185 0 0", (700, 700))]:
        p.write_text(line + "\n")
        K = read_calibration(p, 3, SIZES[:3])
        assert (K[0, 0, 0], K[0, 1, 1]) == f and K[0, 0, 2] == 612.5


def test_colmap_camera_per_image_and_rescaling(tmp_path):
    p = tmp_path / "cameras.txt"
    p.write_text("1 PINHOLE 2452 740 1400 1400 1226 370\n2 PINHOLE 2452 740 1500 1500 1226 370\n3 PINHOLE 2452 740 1600 1600 1226 370\n")
    K = read_calibration(p, 3, SIZES[:3])  # images at half the calibrated resolution
    np.testing.assert_allclose(K[:, 0, 0], [700, 750, 800])
    np.testing.assert_allclose(K[0, :2, 2], [612.5, 184.5])  # pixel centres: (x + 0.5) scales by 1/2
    with pytest.raises(InputError, match="3 cameras for 2 images"):
        read_calibration(p, 2)
    p.write_text("1 PINHOLE 1000 1000 700 700 500 500\n")
    with pytest.raises(InputError, match="does not match image size"):
        read_calibration(p, 3, SIZES[:3])


def test_colmap_binary_through_pycolmap(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=1226, height=370, params=[707.0912, 602.3873, 183.6104, 0.0]))
    rec.write(tmp_path)
    K = read_calibration(tmp_path / "cameras.bin", 3, SIZES[:3])  # beside images.bin / points3D.bin
    np.testing.assert_allclose(K[0], KITTI_K, atol=1e-9)
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "my_cameras.bin").write_bytes((tmp_path / "cameras.bin").read_bytes())
    np.testing.assert_allclose(read_calibration(alone / "my_cameras.bin", 3)[0], KITTI_K, atol=1e-9)
    (alone / "bad.bin").write_bytes(b"\x05\x00\x00")
    with pytest.raises(InputError, match="bad.bin"):
        read_calibration(alone / "bad.bin", 3)


@pytest.mark.parametrize("text, message", [
    ("1 2 3\n4 5 6\n", "found 6 numbers"),
    ("700 0 600\n0 700 x\n0 0 1\n", "'x' is not a number"),
    ("-700 0 600\n0 700 180\n0 0 1\n", "non-positive focal"),
    ("700 0 600\n0 700 180\n0 nan 1\n", "NaN"),
    ("P0: 1 2 3\n", "12 numbers"),
    ("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n", "no P0"),
    ("1 FULL_OPENCV 100 100 1 1 1 1 0 0 0 0 0 0 0 0\n", "not supported"),
    ("1 PINHOLE 100 100 700 700 50\n", "needs 4 parameters"),
    ("", "empty"),
])
def test_malformed_files_name_the_file_and_the_problem(tmp_path, text, message):
    p = tmp_path / "calib_bad.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=message) as e:
        read_calibration(p, 3)
    assert "calib_bad.txt" in str(e.value)


def test_missing_file_and_K_from_focal(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_calibration(tmp_path / "nope.txt", 3)
    K = K_from_focal(1000.0, np.array([[1001, 501], [2001, 1001]]))
    np.testing.assert_allclose(K[1], [[1000, 0, 1000], [0, 1000, 500], [0, 0, 1]])
    with pytest.raises(InputError):
        K_from_focal(-5, SIZES)
