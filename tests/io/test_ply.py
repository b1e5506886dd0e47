"""PLY: binary little-endian, round trip, and a second reader (pycolmap) agrees."""

import numpy as np
import pycolmap
import pytest

from core.errors import InputError
from core.io.ply import read_ply, write_ply


def test_round_trip_drops_non_finite_points(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3))
    pts[5] = np.nan
    cols = rng.integers(0, 256, size=(100, 3), dtype=np.uint8)
    write_ply(tmp_path / "p.ply", pts, cols)
    data = (tmp_path / "p.ply").read_bytes()
    assert b"format binary_little_endian 1.0" in data[:200] and b"element vertex 99" in data[:200]
    p, c = read_ply(tmp_path / "p.ply")
    keep = np.arange(100) != 5
    np.testing.assert_allclose(p, pts[keep].astype(np.float32))
    np.testing.assert_array_equal(c, cols[keep])


def test_pycolmap_reads_our_ply(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3))
    write_ply(tmp_path / "p.ply", pts, np.full((50, 3), 200, np.uint8))
    rec = pycolmap.Reconstruction()
    rec.import_PLY(str(tmp_path / "p.ply"))
    assert rec.num_points3D() == 50
    xyz = np.array(sorted(tuple(p.xyz) for p in rec.points3D.values()))
    np.testing.assert_allclose(xyz, np.array(sorted(map(tuple, pts.astype(np.float32)))), atol=1e-6)


def test_empty_cloud_and_bad_files(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert read_ply(tmp_path / "e.ply")[0].shape == (0, 3)
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(InputError):
        read_ply(tmp_path / "x.ply")
