"""The front-end stage on real KITTI frames: verified graph, cache reuse, cancellation, process pool."""

import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

from core.errors import Cancelled
from core.frontend.features import FeatureOptions
from core.frontend.matching import MatchOptions
from core.frontend.run import FrontendOptions, extract_and_match
from core.tracks import build_tracks
from core.io.calibration import read_calibration
from core.frontend.database import read_database
from core.io.images import list_images
from frontend_data import data_path

FAST = FrontendOptions(features=FeatureOptions(max_features=2000), overlap=2)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Four consecutive frames copied to a scratch folder (so a test may touch them)."""
    kitti = data_path("kitti06_frames000-050")
    d = tmp_path_factory.mktemp("kitti4")
    for k in range(0, 8, 2):
        shutil.copy(kitti / "image_l" / f"{k:06d}.png", d / f"{k:06d}.png")
    s = list_images(d)
    return s, read_calibration(kitti / "calib.txt", len(s), s.sizes)


def _epipolar(F, xi, xj):
    l = np.c_[xj, np.ones(len(xj))] @ F.T
    return np.abs(np.sum(np.c_[xi, np.ones(len(xi))] * l, axis=1)) / np.hypot(l[:, 0], l[:, 1])


def test_calibrated_graph_of_real_frames(frames, tmp_path):
    s, K = frames
    seen = []
    g = extract_and_match(s, K, FAST, progress=lambda s, f, m: seen.append((s, f)), cache=tmp_path / "c.db")
    assert g.calibrated and g.n_images == 4 and g.pairs.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
    assert np.all(g.n_inliers > 100)
    for p in range(len(g.pairs)):
        xi, xj = g.inlier_points(p)
        assert np.median(_epipolar(g.F[p], xi, xj)) < 1.0  # RANSAC threshold 1 px
        Kinv = np.linalg.inv(K[0])
        F_from_E = Kinv.T @ g.E[p] @ Kinv
        assert min(np.abs(F_from_E / np.linalg.norm(F_from_E) - g.F[p]).max(),
                   np.abs(F_from_E / np.linalg.norm(F_from_E) + g.F[p]).max()) < 1e-6
        assert len(g.putative[p]) >= len(g.inliers[p])
    for stage in ("features", "matching"):  # each stage reports itself, from 0 to 1 (issue 17)
        f = [f for s, f in seen if s == stage]
        assert f == sorted(f) and f[-1] == 1.0
    assert [s for s, _ in seen] == sorted((s for s, _ in seen), key=["features", "matching"].index)
    assert build_tracks(g).n_tracks > 500 and all(len(c) == len(k) for c, k in zip(g.colors, g.keypoints))

    # the cache is a COLMAP database that the peers (and read_database) see the same way
    r = read_database(tmp_path / "c.db")
    np.testing.assert_array_equal(r.pairs, g.pairs)
    for p in range(len(g.pairs)):
        np.testing.assert_array_equal(r.inliers[p], g.inliers[p])


def test_cache_skips_extraction_and_matching(frames, tmp_path):
    s, K = frames
    cache = tmp_path / "c.db"
    g1 = extract_and_match(s, K, FAST, cache=cache)
    assert not g1.info["features_cached"] and g1.info["pairs_cached"] == 0
    g2 = extract_and_match(s, K, replace(FAST, threads=1), cache=cache)
    assert g2.info["features_cached"] and g2.info["pairs_cached"] == 5
    assert g2.info["timings_s"]["features"] + g2.info["timings_s"]["matching"] < 0.3 * (
        g1.info["timings_s"]["features"] + g1.info["timings_s"]["matching"])
    np.testing.assert_array_equal(g2.pairs, g1.pairs)
    for a, b in zip(g1.inliers, g2.inliers):
        np.testing.assert_array_equal(a, b)
    # a longer overlap matches only the new pair
    g3 = extract_and_match(s, K, replace(FAST, overlap=3), cache=cache)
    assert g3.info["pairs_cached"] == 5 and len(g3.pairs) == 6
    # other matching options: features kept, pairs redone
    g4 = extract_and_match(s, K, replace(FAST, matching=MatchOptions(ratio=0.7)), cache=cache)
    assert g4.info["features_cached"] and g4.info["pairs_cached"] == 0
    # a changed image invalidates the features
    st = s.paths[1].stat()
    os.utime(s.paths[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    g5 = extract_and_match(s, K, FAST, cache=cache)
    assert not g5.info["features_cached"]


def test_cancel_raises_and_keeps_finished_pairs(frames, tmp_path):
    s, K = frames
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 6  # 4 feature items, then two pairs

    with pytest.raises(Cancelled):
        extract_and_match(s, K, FAST, cancel=cancel, cache=tmp_path / "c.db")
    g = extract_and_match(s, K, FAST, cache=tmp_path / "c.db")
    assert g.info["features_cached"] and g.info["pairs_cached"] == 2


def test_process_pool_gives_the_same_graph(frames):
    s, _ = frames
    o = replace(FAST, features=FeatureOptions(max_features=800), overlap=1)
    one = extract_and_match(s, None, o)
    two = extract_and_match(s, None, replace(o, threads=2))
    assert not one.calibrated and one.E is None
    np.testing.assert_array_equal(one.pairs, two.pairs)
    for a, b in zip(one.inliers, two.inliers):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(one.F, two.F)
