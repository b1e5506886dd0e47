"""The reference poses that photo sets ship with are read into Linea's convention (camera from world, centres)."""

from __future__ import annotations

import numpy as np

from core.benchmark.reference import median_spacing, read_reference
from core.io.colmap_model import write_sparse
from core.io.images import list_images
from tests.conftest import data_path
from tests.helpers import solve_scene


def _centre_is_null_of(P, C):
    return np.abs(P @ np.r_[C, 1.0]).max() < 1e-9 * np.abs(P).max()


def test_middlebury_centres_are_the_null_points_of_the_published_cameras():
    folder = data_path("middlebury_temple_ring")
    names = list_images(folder).names
    R, C, source = read_reference(folder, names)
    assert source.endswith("templeSR_par.txt") and np.isfinite(C).all()
    row = (folder / "templeSR_par.txt").read_text().splitlines()[1].split()
    K, R0, t0 = (np.array(row[1:10], float).reshape(3, 3), np.array(row[10:19], float).reshape(3, 3),
                 np.array(row[19:22], float))
    assert row[0] == names[0] and np.allclose(R[0], R0)
    assert _centre_is_null_of(K @ np.c_[R0, t0], C[0])
    assert 0.1 < median_spacing(C) < 0.5  # neighbours on a ring of radius ~0.6


def test_strecha_rotations_are_camera_from_world():
    folder = data_path("strecha_herzjesu_p8", "images")
    names = list_images(folder).names
    R, C, source = read_reference(folder, names)
    assert source.endswith("gt_dense_cameras") and np.isfinite(C).all()
    rows = [list(map(float, line.split())) for line in
            (folder.parent / "gt_dense_cameras" / f"{names[0]}.camera").read_text().splitlines() if line.strip()]
    K, R_world, c = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
    P = K @ np.c_[R_world.T, -R_world.T @ c]  # the published definition
    assert np.allclose(K @ R[0] @ np.c_[np.eye(3), -C[0]], P)
    assert np.allclose(R[0] @ R[0].T, np.eye(3), atol=1e-5)


def test_a_colmap_reference_model_is_read_by_image_name(tmp_path):
    scene, graph, *_, models = solve_scene("mixed", "vc", True, n=6)
    model = models[0]
    images = tmp_path / "images"
    write_sparse(model, images / "reference")
    names = list(reversed(model.names)) + ["not_in_the_model.jpg"]
    R, C, _ = read_reference(images, names)
    for k, name in enumerate(names[:-1]):
        i = model.names.index(name)
        assert np.allclose(R[k], model.R[i], atol=1e-9) and np.allclose(C[k], model.C[i], atol=1e-9)
    assert np.isnan(C[-1]).all()


def test_a_folder_without_reference_poses_has_none(tmp_path):
    assert read_reference(tmp_path, ["a.jpg", "b.jpg"]) is None
