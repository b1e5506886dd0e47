"""SIFT features: both extractors on a real KITTI frame, sub-pixel keypoint convention, downscaling and colours."""


import cv2
import numpy as np
import pytest

from core.frontend.features import FeatureOptions, extract_features, extract_from_array
from core.io.images import read_image
from frontend_data import data_path



def _frame_path():
    return data_path("kitti06_frames000-050", "image_l", "000000.png")


@pytest.fixture(scope="module")
def frame():
    return read_image(_frame_path())


@pytest.mark.parametrize("backend", ["opencv", "pycolmap"])
def test_real_frame(backend, frame):
    f = extract_features(_frame_path(), FeatureOptions(backend=backend, max_features=4000))
    k = len(f.keypoints)
    assert 2000 < k <= 4000
    assert f.descriptors.shape == (k, 128) and f.descriptors.dtype == np.uint8
    assert f.scale_orientation.shape == (k, 2) and f.size == (1226, 370)
    assert np.all((f.keypoints >= -0.5) & (f.keypoints <= np.array([1226, 370]) - 0.5))
    # RootSIFT scaled like COLMAP: L2 norm close to 512
    assert np.median(np.linalg.norm(f.descriptors.astype(float), axis=1)) == pytest.approx(512, rel=0.05)
    grey, rgb = frame
    xi = np.rint(f.keypoints).astype(int)
    np.testing.assert_array_equal(f.colors, rgb[xi[:, 1], xi[:, 0]])


@pytest.mark.parametrize("backend", ["opencv", "pycolmap"])
def test_keypoints_sit_on_blob_centres_in_linea_pixels(backend):
    """Centre of the top-left pixel is (0, 0): OpenCV's 0.25 px upscaling bias and COLMAP's +0.5 are removed."""
    h, w = 200, 200
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    centres = np.array([[50.3, 60.7], [120.0, 80.0], [150.6, 150.2]])
    img = np.full((h, w), 40.0)
    for cx, cy in centres:
        img += 180 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 4.0 ** 2))
    grey = img.astype(np.uint8)
    f = extract_from_array(grey, None, FeatureOptions(backend=backend))
    for c in centres:
        assert np.min(np.linalg.norm(f.keypoints - c, axis=1)) < 0.1


def test_downscaled_extraction_maps_keypoints_back(frame):
    grey, rgb = frame
    big = cv2.resize(grey, (2452, 740), interpolation=cv2.INTER_CUBIC)
    small = extract_from_array(grey, None, FeatureOptions(max_features=3000))
    f = extract_from_array(big, None, FeatureOptions(max_features=3000, max_image_size=1226))
    assert f.size == (2452, 740)
    # pixel centres scale as (x + 0.5) * 2 - 0.5; the resampling round trip adds a little noise
    expected = (small.keypoints + 0.5) * 2.0 - 0.5
    d = np.array([np.min(np.linalg.norm(expected - k, axis=1)) for k in f.keypoints[:300]])
    assert np.median(d) < 0.3
    assert np.median(f.scale_orientation[:, 0]) == pytest.approx(2 * np.median(small.scale_orientation[:, 0]), rel=0.2)


def test_options_are_checked():
    with pytest.raises(ValueError, match="backend"):
        FeatureOptions(backend="orb")
