"""EXIF focal lengths: the real Sceaux photos, and written tags of both kinds."""


import numpy as np
import pytest
from PIL import Image

from core.io.exif import focal_from_exif
from io_scenes import data_path



def test_real_35mm_equivalent_is_within_two_percent_of_the_calibration():
    f = focal_from_exif(data_path("sceaux_castle", "images", "100_7100.JPG"))  # Kodak Z612, FocalLengthIn35mmFilm = 35
    assert f == pytest.approx(2905.88, rel=0.02)  # K.txt of the dataset


def _jpeg(path, size, tags):
    im = Image.fromarray(np.zeros((size[1], size[0], 3), np.uint8))
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd.update(tags)
    im.save(path, exif=exif)


def test_focal_plane_resolution_wins_and_follows_a_resize(tmp_path):
    # 6 mm lens, 250 px/mm sensor, image written at half the EXIF width
    _jpeg(tmp_path / "a.jpg", (600, 400), {0x920A: 6.0, 0xA20E: 250.0, 0xA210: 4, 0xA002: 1200, 0xA003: 800, 0xA405: 50})
    assert focal_from_exif(tmp_path / "a.jpg") == pytest.approx(6.0 * 250.0 * 0.5)


def test_35mm_rule_for_3_to_2_images_and_none_without_tags(tmp_path):
    _jpeg(tmp_path / "b.jpg", (600, 400), {0xA405: 36})
    assert focal_from_exif(tmp_path / "b.jpg") == pytest.approx(36 / 36 * 600)
    _jpeg(tmp_path / "c.jpg", (600, 400), {})
    assert focal_from_exif(tmp_path / "c.jpg") is None
    assert focal_from_exif(tmp_path / "missing.jpg") is None
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "d.png")
    assert focal_from_exif(tmp_path / "d.png") is None


def test_intrinsics_for_a_whole_folder_or_none():
    from core.io.exif import intrinsics_from_exif
    from core.io.images import list_images

    s = list_images(data_path("sceaux_castle", "images"))
    K = intrinsics_from_exif(s.paths, s.sizes)
    assert K.shape == (11, 3, 3) and K[0, 0, 0] == pytest.approx(2905.88, rel=0.02)
    np.testing.assert_allclose(K[0, :2, 2], (s.sizes[0] - 1) / 2)
    kitti = list_images(data_path("kitti06_frames000-050", "image_l"))
    assert intrinsics_from_exif(kitti.paths[:3], kitti.sizes[:3]) is None
