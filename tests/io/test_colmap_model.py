"""COLMAP model export: pycolmap and COLMAP 3.8 read it, and it projects exactly like the Model."""

import shutil
import subprocess
from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from io_scenes import model_from_scene
from core.io.colmap_model import from_pycolmap, to_pycolmap, write_sparse


def test_reconstruction_matches_the_model(metric_model):
    m = metric_model
    rec = to_pycolmap(m)
    assert rec.num_reg_images() == m.n_registered and rec.num_points3D() == m.tracks.n_tracks
    assert rec.compute_num_observations() == len(m.tracks.track)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-6  # exact scene: COLMAP's own projection agrees
    # ids: image i -> i+1, track t -> t+1, and the observation pixels shift by COLMAP's 0.5
    t = m.tracks
    p = rec.points3D[int(t.track[0]) + 1]
    np.testing.assert_allclose(p.xyz, m.points[t.track[0]])
    np.testing.assert_array_equal(p.color, m.colors[t.track[0]])
    el = [e for e in p.track.elements if e.image_id == t.image[0] + 1][0]
    np.testing.assert_allclose(rec.images[el.image_id].points2D[el.point2D_idx].xy, t.xy[0] + 0.5)
    back = from_pycolmap(rec, m)
    np.testing.assert_allclose(back.P, m.P, atol=1e-9)
    np.testing.assert_allclose(back.K, m.K)


def test_unregistered_images_and_nan_points_are_left_out():
    m = model_from_scene(n=5)
    reg = np.array([True, True, False, True, True])
    pts = m.points.copy()
    pts[:10] = np.nan
    m2 = replace(m, registered=reg, points=pts)
    rec = to_pycolmap(m2)
    assert sorted(rec.reg_image_ids()) == [1, 2, 4, 5]
    assert all(pid > 10 for pid in rec.points3D)
    assert all(e.image_id != 3 for p in rec.points3D.values() for e in p.track.elements)


def test_write_sparse_is_read_by_pycolmap(tmp_path, metric_model):
    write_sparse(metric_model, tmp_path / "sparse")
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_reg_images() == 6 and rec.num_points3D() == metric_model.tracks.n_tracks
    assert rec.images[1].name == "img000.png"


def test_the_export_stores_each_points_reprojection_error(tmp_path, metric_model):
    """COLMAP's GUI and model_analyzer show the stored errors: they must be the model's, not 0 (issue 18 item 9)."""
    rng = np.random.default_rng(0)
    t = metric_model.tracks
    noisy = replace(metric_model, tracks=replace(t, xy=t.xy + rng.normal(0, 0.5, t.xy.shape)))
    write_sparse(noisy, tmp_path / "sparse")
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    stored = np.mean([p.error for p in rec.points3D.values()])
    per_track = np.bincount(t.track, noisy.reprojection_errors(), t.n_tracks) / np.bincount(t.track, minlength=t.n_tracks)
    assert stored > 0.3
    np.testing.assert_allclose(stored, per_track.mean(), rtol=1e-6)


@pytest.mark.skipif(shutil.which("colmap") is None, reason="COLMAP command line (Debian colmap 3.8) not installed")
def test_colmap_3_8_model_analyzer_reads_the_export(tmp_path, metric_model):
    write_sparse(metric_model, tmp_path / "sparse")
    r = subprocess.run(["colmap", "model_analyzer", "--path", str(tmp_path / "sparse")], capture_output=True, text=True, timeout=60)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    assert "Registered images: 6" in text and f"Points: {metric_model.tracks.n_tracks}" in text
