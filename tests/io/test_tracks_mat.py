"""GPSFM track files: the F convention x_i^T F_ij x_j = 0 holds on the real files, and bad files fail clearly."""


import numpy as np
import pytest
import scipy.io

from core.errors import InputError
from core.tracks import build_tracks
from core.io.tracks_mat import read_tracks_mat
from io_scenes import data_path



def _epipolar_px(F, xi, xj):
    """Distance of x_i from the epipolar line F x_j, in pixels."""
    hi = np.c_[xi, np.ones(len(xi))]
    l = np.c_[xj, np.ones(len(xj))] @ F.T
    return np.abs(np.sum(hi * l, axis=1)) / np.hypot(l[:, 0], l[:, 1])


@pytest.mark.parametrize("name", ["House", "Corridor", "Dino 319", "Gustav Vasa"])
def test_real_files_follow_the_x_i_F_ij_x_j_convention(name):
    g, t = read_tracks_mat(data_path("gpsfm_tracks", f"{name}.mat"))
    assert g.K is None and g.E is None and g.info["sizes_estimated"]
    med, swapped = [], []
    for p in range(len(g.pairs)):
        xi, xj = g.inlier_points(p)
        med.append(np.median(_epipolar_px(g.F[p], xi, xj)))
        swapped.append(np.median(_epipolar_px(g.F[p].T, xi, xj)))
    assert np.median(med) < 0.5 and np.max(med) < 3.0  # the inliers lie on their epipolar lines
    assert np.median(swapped) > 20 * np.median(med)  # and the transposed convention does not fit


def test_graph_and_tracks_agree_with_the_file():
    house = data_path("gpsfm_tracks", "House.mat")
    raw = scipy.io.loadmat(house)
    g, t = read_tracks_mat(house)
    n = raw["M"].shape[0] // 2
    assert g.n_images == n == 10 and t.n_tracks == raw["M"].shape[1]
    assert tuple(g.sizes[0]) == (768.0, 576.0)  # the VGG house images are 768 x 576
    # each observation of the tracks is the pixel position in M
    M = raw["M"]
    np.testing.assert_array_equal(t.xy[:, 0], M[2 * t.image, t.track])
    np.testing.assert_array_equal(g.keypoints[t.image[0]][t.keypoint[0]], t.xy[0])
    # inlier counts match pointMatchesInliers[i, j, 0]
    pmi = raw["pointMatchesInliers"][:, :, 0]
    np.testing.assert_array_equal(g.n_inliers, pmi[g.pairs[:, 0], g.pairs[:, 1]])
    # union-find over the pairs gives back the same tracks
    b = build_tracks(g)
    assert b.n_tracks == t.n_tracks and len(b.track) == len(t.track)


def _save(path, **arrays):
    scipy.io.savemat(path, arrays)
    return path


def test_bad_files_are_input_errors(tmp_path):
    M = np.random.default_rng(0).uniform(1, 100, (6, 20))
    FN = np.zeros((9, 9))
    FN[0:3, 3:6] = np.eye(3)
    with pytest.raises(InputError, match="no variable 'FN'"):
        read_tracks_mat(_save(tmp_path / "a.mat", M=M))
    with pytest.raises(InputError, match="no variable 'M'"):
        read_tracks_mat(_save(tmp_path / "b.mat", FN=FN))
    with pytest.raises(InputError, match="FN must be 9 x 9"):
        read_tracks_mat(_save(tmp_path / "c.mat", M=M, FN=np.zeros((6, 6))))
    with pytest.raises(InputError, match="2n x N"):
        read_tracks_mat(_save(tmp_path / "d.mat", M=M[:5], FN=FN))
    Mn = M.copy()
    Mn[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN or Inf"):
        read_tracks_mat(_save(tmp_path / "e.mat", M=Mn, FN=FN))
    (tmp_path / "f.mat").write_bytes(b"not a mat file at all")
    with pytest.raises(InputError, match="f.mat"):
        read_tracks_mat(tmp_path / "f.mat")
    with pytest.raises(InputError, match="not found"):
        read_tracks_mat(tmp_path / "missing.mat")
    g, _ = read_tracks_mat(_save(tmp_path / "ok.mat", M=M, FN=FN))
    assert len(g.pairs) == 1 and tuple(g.pairs[0]) == (0, 1)


def _crash(path, conn):  # a reader that dies as scipy's does on some damaged files
    import os
    import signal

    os.kill(os.getpid(), signal.SIGSEGV)


def _cannot_start(path, conn):
    raise SystemExit(1)


def test_a_reader_that_dies_is_reported_as_a_dead_worker(tmp_path):
    from core.io.tracks_mat import _load

    path = tmp_path / "any.mat"
    path.write_bytes(b"MATLAB 5.0")
    with pytest.raises(InputError, match=r"worker process reading it died \(killed by SIGSEGV\).*damaged file"):
        _load(path, reader=_crash)
    with pytest.raises(RuntimeError, match=r"worker process reading it died \(exit code 1\)"):
        _load(path, reader=_cannot_start)
