"""The benchmark's peers read the same database as Linea and report in its image order (issue 19 item 5)."""

from __future__ import annotations

import numpy as np

from core.benchmark.common import peer_row
from core.benchmark.peers import run_peer
from core.io.colmap_db import write_database
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _database(tmp_path, calibrated=True):
    scene = make_scene(SceneOptions(layout="random", n_cameras=10, n_points=400, seed=3))
    graph = measure(scene, MeasureOptions(noise_px=0.5, calibrated=calibrated, seed=3))
    db = tmp_path / "matches.db"
    write_database(graph, db)
    return scene, graph, db


def test_theia_reconstructs_from_the_databases_matches(tmp_path):
    scene, graph, db = _database(tmp_path)
    res = run_peer("theia", db, None, graph.names, refine_intrinsics=False)
    assert res.error is None, res.error
    row = peer_row(res, (scene.R, scene.C))
    base = np.median(np.linalg.norm(scene.C[:, None] - scene.C[None], axis=2))
    assert row["registered_fraction"] == 1.0
    assert row["position_error"] < 0.01 * base
    assert 0 < row["reprojection_px"] < 1.5 and res.n_observations > 1000
    assert np.allclose(res.focal, graph.K[:, 0, 0])  # a calibration held fixed, as Linea holds it


def test_theia_without_a_database_is_a_failed_row_not_a_crash(tmp_path):
    res = run_peer("theia", None, tmp_path, ["a.png", "b.png", "c.png"])
    assert res.error and "database" in res.error and not res.registered.any()
