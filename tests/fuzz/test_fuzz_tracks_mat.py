"""Fuzzing the GPSFM track-file reader: any file gives a valid (graph, tracks) or an InputError naming it.

Two harnesses. `test_generated_track_files` writes .mat files with
scipy.io.savemat from a mostly well-formed M / FN plus a few drawn defects
(odd rows, wrong-sized FN, NaN/Inf, empty, all-zero or single-observation
tracks, negative/huge/tiny values, other dtypes, non-numeric, sparse,
struct or cell variables, missing or extra keys), so that most examples get
past the early checks and reach the F and size computations.
`test_damaged_bytes` feeds raw bytes: random, a MAT header followed by
garbage, and truncated or byte-flipped copies of generated and real files.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.sparse
from hypothesis import assume, given
from hypothesis import strategies as st

from core.io.tracks_mat import read_tracks_mat
from fuzz_support import call_reader, folder_state, fuzz_settings, scratch
from tests.conftest import DATA

REAL_FILES = sorted((DATA / "gpsfm_tracks").glob("*.mat"))
REAL_SMALL = [p for p in REAL_FILES if p.stat().st_size < 300_000]  # House, Corridor, Dino, Gustav Vasa...

SCALES = [1.0, 1.0, 1.0, 1.0, -1.0, 1e-310, 1e-5, 1e5, 1e300]
SPECIAL = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-320, 1.7e308, -1.7e308, 0.5, 1.0]
DEFECTS = ["nan_M", "inf_M", "nan_FN", "inf_FN", "special_M", "special_FN", "odd_rows", "few_rows", "transpose_M",
           "M_3d", "M_vector", "M_empty", "M_zero_cols", "FN_small", "FN_big", "FN_rect", "FN_vector", "FN_empty",
           "drop_M", "drop_FN", "extra_keys", "all_zero", "single_obs", "M_string", "M_cell", "M_struct",
           "M_sparse", "FN_sparse", "FN_string", "M_complex", "M_bool", "FN_lower_only", "FN_all_zero", "nested"]
DTYPES = [np.float64, np.float64, np.float64, np.float32, np.int16, np.uint8, np.int64, np.uint16, np.complex128]


@st.composite
def track_file(draw) -> tuple[dict, dict]:
    """(variables for savemat, savemat keyword arguments)."""
    n = draw(st.sampled_from([3, 3, 3, 4, 4, 5, 6, 2, 0]))  # mostly enough images, so later checks are reached
    N = draw(st.sampled_from([30, 20, 20, 12, 6, 3, 2, 1, 0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    p_seen = draw(st.sampled_from([0.6, 0.9, 1.0, 0.6, 0.3, 0.05, 0.0]))
    seen = rng.random((n, N)) < p_seen
    with np.errstate(over="ignore"):
        xy = rng.uniform(1, 1500, (n, N, 2)) * draw(st.sampled_from(SCALES))
    xy[~seen] = 0.0
    M = xy.transpose(0, 2, 1).reshape(2 * n, N)
    FN = np.zeros((3 * n, 3 * n))
    f_scale = draw(st.sampled_from(SCALES))
    for i in range(n):
        for j in range(i + 1, n):
            kind = rng.integers(4)  # 0 unmeasured, 1 upper block, 2 lower block (transposed), 3 both
            F = rng.normal(size=(3, 3)) * f_scale
            if kind in (1, 3):
                FN[3 * i:3 * i + 3, 3 * j:3 * j + 3] = F
            if kind in (2, 3):
                FN[3 * j:3 * j + 3, 3 * i:3 * i + 3] = F.T
    variables: dict = {"M": M, "FN": FN}
    n_defects = draw(st.sampled_from([0, 0, 0, 0, 1, 1, 2, 3]))  # many files get past every check
    for defect in draw(st.lists(st.sampled_from(DEFECTS), min_size=n_defects, max_size=n_defects)):
        M, FN = variables.get("M"), variables.get("FN")
        m_ok = isinstance(M, np.ndarray) and M.dtype.kind in "fiuc" and M.size > 0
        fn_ok = isinstance(FN, np.ndarray) and FN.dtype.kind in "fiuc" and FN.size > 0
        if defect in ("nan_M", "inf_M", "special_M") and m_ok:
            M = M.astype(float)
            v = {"nan_M": np.nan, "inf_M": np.inf}.get(defect) or draw(st.sampled_from(SPECIAL))
            M.flat[draw(st.integers(0, M.size - 1))] = v
        elif defect in ("nan_FN", "inf_FN", "special_FN") and fn_ok:
            FN = FN.astype(float)
            v = {"nan_FN": np.nan, "inf_FN": -np.inf}.get(defect) or draw(st.sampled_from(SPECIAL))
            FN.flat[draw(st.integers(0, FN.size - 1))] = v
        elif defect == "odd_rows" and m_ok:
            M = M[:-1]
        elif defect == "few_rows" and m_ok:
            M = M[:4]
        elif defect == "transpose_M" and m_ok:
            M = M.T
        elif defect == "M_3d" and m_ok:
            M = M.reshape(1, *M.shape)
        elif defect == "M_vector" and m_ok:
            M = M.ravel()
        elif defect == "M_empty":
            M = np.zeros((0, 0))
        elif defect == "M_zero_cols":
            M = np.zeros((2 * n, 0))
        elif defect == "FN_small" and fn_ok and FN.ndim == 2:
            FN = FN[:-3, :-3]
        elif defect == "FN_big" and fn_ok and FN.ndim == 2:
            FN = np.pad(FN, ((0, 3), (0, 3)))
        elif defect == "FN_rect" and fn_ok and FN.ndim == 2:
            FN = FN[:, :-1]
        elif defect == "FN_vector" and fn_ok:
            FN = FN.ravel()
        elif defect == "FN_empty":
            FN = np.zeros((0, 0))
        elif defect == "drop_M":
            M = None
        elif defect == "drop_FN":
            FN = None
        elif defect == "extra_keys":
            variables[draw(st.sampled_from(["pointMatchesInliers", "x", "names", "K", "a" * 31]))] = draw(st.sampled_from([
                np.zeros((3, 3, 2), np.uint16), "some text", np.array(["a", "bc"], dtype=object), {"f": 1.0},
                np.arange(5.0), np.zeros((0, 0))]))
        elif defect == "all_zero" and m_ok:
            M = np.zeros_like(M)
        elif defect == "single_obs" and m_ok and M.ndim == 2 and M.shape[0] % 2 == 0 and M.shape[0]:
            M = M.copy()
            M[2:] = 0.0
        elif defect == "M_string":
            M = "M as text"
        elif defect == "M_cell":
            M = np.array([np.arange(3.0), "x"], dtype=object)
        elif defect == "M_struct":
            M = {"x": M if M is not None else 1.0}
        elif defect == "M_sparse" and m_ok and M.ndim == 2:
            M = scipy.sparse.csc_matrix(np.real(M).astype(float))
        elif defect == "FN_sparse" and fn_ok and FN.ndim == 2:
            FN = scipy.sparse.csc_matrix(np.real(FN).astype(float))
        elif defect == "FN_string":
            FN = "FN"
        elif defect == "M_complex" and m_ok:
            M = M + 1j * draw(st.sampled_from([0.0, 1.0, np.nan]))
        elif defect == "M_bool" and m_ok:
            M = np.real(M) != 0
        elif defect == "FN_lower_only" and fn_ok and FN.ndim == 2 and FN.shape[0] == FN.shape[1]:
            FN = np.tril(FN)
        elif defect == "FN_all_zero" and fn_ok:
            FN = np.zeros_like(FN)
        elif defect == "nested":
            variables["tracks"] = {"M": M, "FN": FN}
        for key, value in (("M", M), ("FN", FN)):
            if value is None:
                variables.pop(key, None)
            else:
                variables[key] = value
    dtype = draw(st.sampled_from(DTYPES))
    for key in ("M", "FN"):
        a = variables.get(key)
        if isinstance(a, np.ndarray) and a.dtype.kind in "fc" and dtype is not np.float64 and draw(st.booleans()):
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                variables[key] = (np.real(a) if np.dtype(dtype).kind != "c" else a).astype(dtype)
    options = {"do_compression": draw(st.booleans()), "format": draw(st.sampled_from(["5", "5", "4"])),
               "oned_as": draw(st.sampled_from(["row", "column"]))}
    return variables, options


def check_tracks(path: Path, result) -> None:
    """What read_tracks_mat promises about a graph and tracks it returns."""
    graph, tracks = result
    n = graph.n_images
    assert n >= 3 and len(graph.names) == n == len(set(graph.names)) == len(graph.keypoints)
    assert graph.K is None and graph.E is None
    assert graph.sizes.shape == (n, 2) and np.all(np.isfinite(graph.sizes)) and np.all(graph.sizes > 0), graph.sizes
    for kp in graph.keypoints:
        assert kp.ndim == 2 and kp.shape[1] == 2 and np.all(np.isfinite(kp))
    P = len(graph.pairs)
    assert graph.pairs.shape == (P, 2) and graph.pairs.dtype.kind == "i"
    assert np.all(graph.pairs[:, 0] >= 0) and np.all(graph.pairs[:, 0] < graph.pairs[:, 1]) and np.all(graph.pairs[:, 1] < n)
    assert len({tuple(p) for p in graph.pairs.tolist()}) == P
    assert graph.F.shape == (P, 3, 3) and np.all(np.isfinite(graph.F)), graph.F
    np.testing.assert_allclose(np.linalg.norm(graph.F, axis=(1, 2)), 1.0, rtol=1e-9)
    assert len(graph.inliers) == P
    for (i, j), m in zip(graph.pairs, graph.inliers):
        assert m.ndim == 2 and m.shape[1] == 2 and m.dtype.kind == "i"
        if len(m):
            assert m.min() >= 0 and m[:, 0].max() < len(graph.keypoints[i]) and m[:, 1].max() < len(graph.keypoints[j])
    k = len(tracks.track)
    assert tracks.image.shape == tracks.keypoint.shape == (k,) and tracks.xy.shape == (k, 2)
    assert tracks.n_tracks >= 1 and np.all(np.isfinite(tracks.xy))
    assert np.all((0 <= tracks.track) & (tracks.track < tracks.n_tracks)) and np.all((0 <= tracks.image) & (tracks.image < n))
    assert np.all(tracks.lengths >= 2)  # single-view tracks are dropped
    counts = np.array([len(kp) for kp in graph.keypoints])
    assert np.all((0 <= tracks.keypoint) & (tracks.keypoint < counts[tracks.image]))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    assert np.array_equal(np.concatenate(graph.keypoints)[offsets[tracks.image] + tracks.keypoint], tracks.xy)
    assert graph.info["n_tracks"] == tracks.n_tracks


def read_and_check(path: Path) -> None:
    before = folder_state(path.parent)
    result = call_reader(read_tracks_mat, path)
    if result is not None:
        check_tracks(path, result)
    assert folder_state(path.parent) == before, "the reader changed its input folder"


@given(track_file(), st.sampled_from(["tracks.mat", "House copy.mat", "straße 東京.mat", "T" * 150 + ".mat"]))
@fuzz_settings()
def test_generated_track_files(case, name):
    variables, options = case
    with scratch() as d:
        path = d / name
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                scipy.io.savemat(path, variables, **options)
        except Exception:  # savemat cannot write this combination (e.g. a struct in format 4)
            assume(False)
        read_and_check(path)


def _mat_bytes(variables: dict, compressed: bool) -> bytes:
    b = io.BytesIO()
    scipy.io.savemat(b, variables, do_compression=compressed)
    return b.getvalue()


def _seeds() -> list[bytes]:
    """Valid files to damage: a small generated one and real ones, each compressed (as shipped) and not."""
    rng = np.random.default_rng(0)
    M = rng.uniform(1, 500, (8, 12))
    FN = np.zeros((12, 12))
    FN[0:3, 3:6] = FN[3:6, 6:9] = FN[0:3, 9:12] = rng.normal(size=(3, 3))
    out = [_mat_bytes({"M": M, "FN": FN}, c) for c in (True, False)]
    for p in REAL_SMALL[:2]:
        out.append(p.read_bytes())
        raw = {k: v for k, v in scipy.io.loadmat(p).items() if not k.startswith("__")}
        out.append(_mat_bytes(raw, False))  # uncompressed: flipped bytes land in the numbers, not in zlib
    return out


SEEDS = _seeds()


@st.composite
def damaged_bytes(draw) -> bytes:
    kind = draw(st.sampled_from(["random", "header", "truncate", "flip", "truncate_flip"]))
    if kind == "random":
        return draw(st.binary(max_size=4096))
    seed = draw(st.sampled_from(SEEDS))
    if kind == "header":
        return seed[:draw(st.integers(0, 140))] + draw(st.binary(max_size=2048))
    data = bytearray(seed)
    if kind in ("truncate", "truncate_flip"):
        data = data[:draw(st.integers(0, len(data)))]
    if kind in ("flip", "truncate_flip") and data:
        for _ in range(draw(st.integers(1, 8))):
            k = draw(st.integers(0, len(data) - 1))
            data[k] = draw(st.integers(0, 255))
    return bytes(data)


@given(damaged_bytes())
@fuzz_settings()
def test_damaged_bytes(data):
    with scratch() as d:
        path = d / "damaged.mat"
        path.write_bytes(data)
        read_and_check(path)


@pytest.mark.skipif(not REAL_SMALL, reason="gpsfm_tracks data set not available")
def test_the_real_files_pass_the_harness_invariants():
    """The invariants hold on real files (so a fuzz failure is not the checker's fault)."""
    for p in REAL_SMALL:
        check_tracks(p, read_tracks_mat(p))
