"""Synthetic metric models for the exporter tests (a uniquely named module: conftest names clash across folders)."""

import os
from pathlib import Path

import numpy as np
import pytest

from core.geometry import projection_from_pose
from core.tracks import Tracks
from core.model import Model
from core.synthetic import SceneOptions, make_scene


def model_from_scene(n=6, n_points=400, layout="kitti", seed=0, noise_px=0.0):
    """A Model whose tracks are the exact (or noisy) projections of a synthetic scene."""
    sc = make_scene(SceneOptions(layout=layout, n_cameras=n, n_points=n_points, seed=seed))
    x, vis = sc.project(), sc.visible
    keep = vis.sum(axis=0) >= 2
    vis, x, pts = vis[:, keep], x[:, keep], sc.points[keep]
    track, image = np.nonzero(vis.T)
    xy = x[image, track] + np.random.default_rng(seed).normal(scale=noise_px, size=(len(track), 2))
    rank = np.cumsum(vis, axis=1) - 1
    tracks = Tracks(track, image, rank[image, track], xy, vis.shape[1])
    colors = np.random.default_rng(seed).integers(0, 256, size=(len(pts), 3), dtype=np.uint8)
    return Model(names=[f"img{i:03d}.png" for i in range(n)], sizes=sc.sizes.copy(), registered=np.ones(n, bool),
                 P=projection_from_pose(sc.K, sc.R, sc.C), points=pts, tracks=tracks, K=sc.K.copy(), R=sc.R.copy(),
                 C=sc.C.copy(), colors=colors, metric=True)


def data_path(*parts) -> Path:
    """A file of the shared datasets (LINEA_DATA overrides the location); the test is skipped when it is absent."""
    root = Path(os.environ.get("LINEA_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))
    p = root.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"dataset not available: {p}")
    return p
