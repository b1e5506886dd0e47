"""Image folders: what is listed, in which order, and what is skipped with a warning."""

import logging
import shutil
import zlib

import numpy as np
import pytest
from PIL import Image

from core.errors import InputError
from core.io.images import list_images, natural_key, read_image
from io_scenes import data_path


def _png(path, w=64, h=48, value=None):
    rng = np.random.default_rng(zlib.crc32(str(path).encode()))  # distinct pixels per name
    a = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8) if value is None else np.full((h, w, 3), value, np.uint8)
    Image.fromarray(a).save(path)
    return a


def test_natural_order_mixed_formats_and_case(tmp_path):
    for name in ["frame10.PNG", "frame2.jpg", "frame1.TIFF", "frame3.JPEG", "frame11.tif"]:
        _png(tmp_path / name)
    s = list_images(tmp_path)
    assert s.names == ("frame1.TIFF", "frame2.jpg", "frame3.JPEG", "frame10.PNG", "frame11.tif")
    assert s.sizes.shape == (5, 2) and np.all(s.sizes == [64, 48])
    assert sorted(["a10", "a9", "a100"], key=natural_key) == ["a9", "a10", "a100"]


def test_other_and_broken_files_are_skipped_with_a_warning_naming_them(tmp_path, caplog):
    for k in range(3):
        _png(tmp_path / f"ok{k}.png")
    (tmp_path / "holiday.HEIC").write_bytes(b"not read by Linea")
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG not really")
    good = tmp_path / "ok0.png"
    data = good.read_bytes()
    (tmp_path / "truncated.png").write_bytes(data[: len(data) // 2])
    _png(tmp_path / "big.jpg", 256, 256)
    jpg = (tmp_path / "big.jpg").read_bytes()
    (tmp_path / "truncated.jpg").write_bytes(jpg[: len(jpg) // 2])
    (tmp_path / "big.jpg").unlink()
    (tmp_path / "sub").mkdir()
    with caplog.at_level(logging.WARNING):
        s = list_images(tmp_path)
    assert s.names == ("ok0.png", "ok1.png", "ok2.png")
    text = caplog.text
    for name in ["holiday.HEIC", "empty.jpg", "garbage.png", "truncated.png", "truncated.jpg"]:
        assert name in text and name in s.skipped


def test_companion_files_are_left_out_without_a_warning(tmp_path, caplog):
    """A calibration file, poses or a licence beside the images is no cause for a warning (issue 18 item 9)."""
    for k in range(3):
        _png(tmp_path / f"ok{k}.png")
    for name in ("calib.txt", "poses.txt", "LICENSE.md"):
        (tmp_path / name).write_text("x")
    with caplog.at_level(logging.INFO):
        s = list_images(tmp_path)
    assert s.names == ("ok0.png", "ok1.png", "ok2.png") and set(s.skipped) == {"calib.txt", "poses.txt", "LICENSE.md"}
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert "calib.txt" in caplog.text  # said at info level


def test_exact_copies_are_skipped_with_a_warning_naming_the_original(tmp_path, caplog):
    for k in range(3):
        _png(tmp_path / f"f{k}.png")
    shutil.copy(tmp_path / "f1.png", tmp_path / "g copy.png")  # later in natural order
    with caplog.at_level(logging.WARNING):
        s = list_images(tmp_path)
    assert s.names == ("f0.png", "f1.png", "f2.png") and s.skipped == ("g copy.png",)
    assert "g copy.png" in caplog.text and "copy of f1.png" in caplog.text


def test_too_few_or_no_images_is_a_one_line_input_error(tmp_path):
    with pytest.raises(InputError, match="no readable"):
        list_images(tmp_path)
    _png(tmp_path / "a.png")
    _png(tmp_path / "b.png")
    with pytest.raises(InputError, match="at least 3") as e:
        list_images(tmp_path)
    assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="not a folder"):
        list_images(tmp_path / "missing")


def test_reader_gives_grey_and_colour_and_honours_exif_orientation(tmp_path):
    a = np.zeros((40, 60, 3), np.uint8)
    a[:10, :20] = (255, 0, 0)  # red block in the top-left corner
    im = Image.fromarray(a)
    exif = Image.Exif()
    exif[274] = 6  # stored rotated: display needs a 90 degree clockwise turn
    im.save(tmp_path / "rot.jpg", exif=exif, quality=95)
    for k in range(2):
        _png(tmp_path / f"p{k}.png")
    s = list_images(tmp_path)
    i = s.names.index("rot.jpg")
    assert tuple(s.sizes[i]) == (40, 60)  # upright size: width and height swapped
    grey, rgb = read_image(s.paths[i])
    assert rgb.shape == (60, 40, 3) and grey.shape == (60, 40) and grey.dtype == np.uint8
    assert rgb[5, 35, 0] > 200 and rgb[5, 35, 2] < 60  # the red block is now top-right


def test_real_kitti_frames_grey_png():
    s = list_images(data_path("kitti06_frames000-050", "image_l"))
    assert len(s) == 51 and s.names[0] == "000000.png" and tuple(s.sizes[0]) == (1226, 370)
    grey, rgb = read_image(s.paths[0])
    assert grey.shape == (370, 1226) and rgb.shape == (370, 1226, 3)
    assert np.array_equal(rgb[..., 0], grey)


def test_sixteen_bit_png_is_scaled_not_clipped(tmp_path):
    a = (np.arange(64 * 48).reshape(48, 64) * 20).astype(np.uint16)
    Image.fromarray(a).save(tmp_path / "deep.png")
    grey, _ = read_image(tmp_path / "deep.png")
    assert grey.max() > 10 and grey.max() < 255 and len(np.unique(grey)) > 10
