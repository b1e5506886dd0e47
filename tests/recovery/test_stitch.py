"""Stitching Euclidean triplets into one frame: exact without noise, and no scale drift with it."""

import numpy as np
import pytest

from core.evaluate import pose_errors
from core.geometry import project_to_so3
from core.recovery.stitch import stitch
from core.synthetic import SceneOptions, make_scene


def _triplet_frames(s, triplets, noise, rng):
    """Each triplet's cameras in a frame of its own (random similarity), centres moved by `noise` x baseline."""
    m = len(triplets)
    Q = project_to_so3(rng.normal(size=(m, 3, 3)))
    scale = np.exp(rng.uniform(-2, 2, m))
    shift = rng.normal(size=(m, 3)) * 10
    Cg, Rg = s.C[triplets], s.R[triplets]  # (m, 3, 3), (m, 3, 3, 3)
    base = np.linalg.norm(Cg[:, 1] - Cg[:, 0], axis=1)
    Cg = Cg + noise * base[:, None, None] * rng.normal(size=Cg.shape)
    C = scale[:, None, None] * np.einsum("mij,mkj->mki", Q, Cg) + shift[:, None]
    R = Rg @ np.swapaxes(Q, 1, 2)[:, None]  # R_local = R_world Q^T
    return R, C


def _chain(n):
    i = np.arange(n - 3)
    return np.concatenate([np.c_[i, i + 1, i + 2], np.c_[i, i + 1, i + 3]])


def _stitched_errors(s, tri, R, C):
    part = stitch(tri, s.n_cameras, np.zeros(len(tri)), R=R, C=C)[0]
    n = s.n_cameras
    Rf, Cf = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    Rf[part.cameras], Cf[part.cameras] = part.R, part.C
    reg = np.zeros(n, bool)
    reg[part.cameras] = True
    return part, Rf, Cf, reg


@pytest.mark.parametrize("layout", ["kitti", "line"])
def test_noise_free_chain_is_stitched_exactly(layout):
    s = make_scene(SceneOptions(layout=layout, n_cameras=60, n_points=100, seed=3))
    tri = _chain(60)
    R, C = _triplet_frames(s, tri, 0.0, np.random.default_rng(0))
    part, Rf, Cf, reg = _stitched_errors(s, tri, R, C)
    assert reg.all()
    e = pose_errors(Rf, Cf, reg, s.R, s.C)
    length = np.linalg.norm(s.C[-1] - s.C[0])
    assert e.mean_position < 1e-9 * length
    assert e.mean_rotation < 1e-6


def test_long_noisy_chain_keeps_its_scale():
    """300 cameras, each triplet's centres off by 1 % of its baseline (no bias).

    The spacing of the stitched cameras must follow the truth along the whole
    sequence. Solving the scales together with the centres shrank it away from
    the root: on a 200-camera sequence the step length drifted by a factor of
    4000 from the middle to the ends."""
    n = 300
    s = make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=100, seed=4))
    tri = _chain(n)
    R, C = _triplet_frames(s, tri, 0.01, np.random.default_rng(1))
    part, Rf, Cf, reg = _stitched_errors(s, tri, R, C)
    assert reg.all()
    step = np.linalg.norm(np.diff(Cf, axis=0), axis=1) / np.linalg.norm(np.diff(s.C, axis=0), axis=1)
    step = step / np.median(step)
    # in windows of 20 cameras (the noise of one step is several %): no window off by more than 15 %
    windows = np.median(step[: len(step) // 20 * 20].reshape(-1, 20), axis=1)
    assert np.all(np.abs(np.log(windows)) < 0.15), windows
    e = pose_errors(Rf, Cf, reg, s.R, s.C)
    assert e.mean_position < 0.02 * np.linalg.norm(s.C[-1] - s.C[0])  # measured: 1.1 %
