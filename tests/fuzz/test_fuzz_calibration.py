"""Fuzzing the calibration reader: any file gives valid intrinsics or an InputError naming it.

`test_text_calibration_files` writes K.txt, KITTI calib.txt and COLMAP
cameras.txt variants, built from plausible values and then damaged (wrong
counts, non-numeric or unicode tokens, NaN/Inf, negative, zero, tiny and huge
numbers, comments, commas, labels, blank lines, other encodings), plus
arbitrary text and binary garbage. `test_binary_cameras_bin` writes COLMAP
cameras.bin records (wrong counts, unknown models, odd parameter numbers,
extreme sizes) that go through pycolmap, truncated or byte-flipped.
Valid intrinsics: (n, 3, 3), finite, upper triangular with K[2,2] = 1,
positive focal lengths and a finite inverse.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from core.io.calibration import read_calibration
from fuzz_support import call_reader, folder_state, fuzz_settings, scratch

MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12,
          "OPENCV_FISHEYE": 8, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12}
SUPPORTED = ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]
MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5,
             "FULL_OPENCV": 6, "FOV": 7, "SIMPLE_RADIAL_FISHEYE": 8, "RADIAL_FISHEYE": 9, "THIN_PRISM_FISHEYE": 10}
ODD_TOKENS = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e999", "1e-320", "-0", "0", "0.0", "1e308",
              "-1e308", "5e-324", "١٢٣", "1_000", "0x10", "1e", "--1", "½", "七", "∞", "+", ".", "e5", "1.2.3", "P0:",
              "#", ",", ";", "[", "]", "\u00a0", "\ufeff700", "700\u200b", "𝟕𝟎𝟎", "seven", "NULL", "None", "true"]
SIZES = [None, np.array([[1226.0, 370.0]]), np.array([[613.0, 185.0]]), np.array([[640.0, 480.0]]),
         np.array([[1.0, 1.0]]), np.array([[4000.0, 3000.0]])]
NAMES = ["calib.txt", "K.txt", "cameras.txt", "calibration", "intrinsics.TXT", "kalibrierung ü 東京.txt", "c" * 180 + ".txt"]


def fmt(x: float, style: int) -> str:
    return [repr, "{:e}".format, "{:.3f}".format, "{:g}".format, lambda v: str(int(v)) if np.isfinite(v) else repr(v)][style](x)


number = st.one_of(
    st.floats(100, 3000), st.floats(-10, 2000), st.just(0.0), st.just(1.0),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e-300, 1e-300), st.sampled_from([1e308, -1e308, 5e-324]),
)


@st.composite
def token(draw, value: float) -> str:
    """`value` written in some number format, or (rarely) replaced by an odd token."""
    if draw(st.integers(0, 49)) == 0:
        return draw(st.sampled_from(ODD_TOKENS) | st.text(max_size=6))
    return fmt(value, draw(st.integers(0, 4)))


@st.composite
def K_values(draw) -> list[float]:
    fx = draw(st.floats(100, 3000))
    K = [fx, 0.0, draw(st.floats(0, 2000)), 0.0, draw(st.sampled_from([fx, fx * 1.01])), draw(st.floats(0, 2000)), 0.0, 0.0, 1.0]
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2]))):  # a damaged entry: sign, zero, NaN, a lower-triangle value, a scale
        K[draw(st.integers(0, 8))] = draw(number)
    if draw(st.integers(0, 9)) == 0:
        K = [v * draw(st.sampled_from([-1.0, 1e-12, 1e300, 2.0])) for v in K]
    return K


@st.composite
def calibration_text(draw) -> str:
    kind = draw(st.sampled_from(["K"] * 3 + ["kitti"] * 3 + ["colmap"] * 4 + ["text", "numbers"]))
    sep = draw(st.sampled_from([" ", " ", "\t", ", ", ",", "  "]))
    nl = draw(st.sampled_from(["\n", "\n", "\r\n", "\r", "\n\n"]))
    lines: list[str] = []
    if draw(st.booleans()):
        lines.append(draw(st.sampled_from(["# calibration", "# Camera list with one line of data per camera:",
                                           "#", "% matlab", ""])))
    if kind == "K":
        vals = [draw(token(v)) for v in draw(K_values())]
        vals = vals[:draw(st.sampled_from([9] * 6 + [8, 10, 6, 12, 3, 0]))] + ["1"] * draw(st.sampled_from([0] * 6 + [1, 3]))
        rows = draw(st.sampled_from([3, 3, 1, 9]))
        step = max(1, -(-len(vals) // rows))
        lines += [sep.join(vals[k:k + step]) for k in range(0, len(vals), step)]
    elif kind == "kitti":
        labelled = draw(st.booleans())
        for label in draw(st.lists(st.sampled_from(["P0:", "P1:", "P2:", "P3:", "R0_rect:", "Tr:", "P_rect_00:", "P0"]),
                                   min_size=1, max_size=4)):
            K = draw(K_values())
            P = [K[0], K[1], K[2], draw(st.sampled_from([0.0, -379.8])), K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
            toks = [draw(token(v)) for v in P][:draw(st.sampled_from([12] * 6 + [11, 13, 9]))]
            lines.append(((label + " ") if labelled else "") + sep.join(toks))
    elif kind == "colmap":
        for cam_id in range(1, draw(st.integers(1, 4)) + 1):
            model = draw(st.sampled_from(SUPPORTED * 3 + list(MODELS)))
            w, h = draw(st.sampled_from([(1226, 370)] * 3 + [(2452, 740), (640, 480), (0, 0), (-5, 100)]))
            params = [draw(st.floats(100, 3000)), draw(st.floats(0, 2000)), draw(st.floats(0, 2000))]
            params += [draw(st.floats(-0.5, 0.5)) for _ in range(MODELS[model])]
            params = params[:MODELS[model] + draw(st.sampled_from([0] * 6 + [-1, 1]))]
            fields = [str(cam_id), draw(st.sampled_from([model] * 4 + [model.lower(), "UNKNOWN_MODEL", "1"])),
                      draw(token(float(w))), draw(token(float(h)))] + [draw(token(v)) for v in params]
            if draw(st.integers(0, 19)) == 0:
                fields[draw(st.integers(0, len(fields) - 1))] = draw(st.sampled_from(ODD_TOKENS))
            lines.append(" ".join(fields))
    elif kind == "numbers":
        lines += [sep.join(draw(token(draw(number)))
                           for _ in range(draw(st.integers(0, 13)))) for _ in range(draw(st.integers(0, 4)))]
    else:
        lines.append(draw(st.text(max_size=300)))
    if draw(st.integers(0, 4)) == 0:
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["", "   ", "# comment", "P1: 1 2 3", "\x00"])))
    return nl.join(lines) + draw(st.sampled_from(["", "\n", nl]))


@st.composite
def calibration_bytes(draw) -> bytes:
    if draw(st.integers(0, 19)) == 0:
        return draw(st.binary(max_size=600))
    text = draw(calibration_text())
    encoding = draw(st.sampled_from(["utf-8"] * 6 + ["utf-8-sig", "utf-16", "latin-1"]))
    return text.encode(encoding, errors="replace")


def check_K(K: np.ndarray, n: int) -> None:
    assert isinstance(K, np.ndarray) and K.shape == (n, 3, 3)
    assert np.all(np.isfinite(K)), K
    assert np.all(K[:, 2, 2] == 1.0)
    assert np.all(np.abs(K[:, 2, :2]) <= 1e-9) and np.all(np.abs(K[:, 1, 0]) <= 1e-9), K  # the reader's tolerance
    assert np.all(K[:, 0, 0] > 0) and np.all(K[:, 1, 1] > 0), K
    with np.errstate(all="ignore"):
        assert np.all(np.isfinite(np.linalg.inv(K))), K


def read_and_check(path: Path, n: int, sizes) -> None:
    before = folder_state(path.parent)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # overflow / division by zero inside the reader is a bug
        K = call_reader(read_calibration, path, n, None if sizes is None else np.repeat(sizes, n, axis=0))
    if K is not None:
        check_K(K, n)
    assert folder_state(path.parent) == before, "the reader changed its input folder"


@given(calibration_bytes(), st.sampled_from(NAMES), st.integers(1, 5), st.sampled_from(SIZES))
@fuzz_settings()
def test_text_calibration_files(data, name, n, sizes):
    with scratch() as d:
        path = d / name
        path.write_bytes(data)
        read_and_check(path, n, sizes)


@st.composite
def cameras_bin(draw) -> bytes:
    """COLMAP's cameras.bin: uint64 count, then per camera int32 id, int32 model, uint64 w, h, float64 params."""
    cams = []
    for k in range(draw(st.sampled_from([1, 1, 1, 2, 3, 4, 0]))):
        model = draw(st.sampled_from(SUPPORTED * 3 + list(MODEL_IDS)))
        model_id = draw(st.sampled_from([MODEL_IDS[model]] * 12 + [-1, 99, 2**31 - 1]))
        n_params = MODELS[model] + draw(st.sampled_from([0] * 12 + [-1, 1]))
        cam_id = draw(st.sampled_from([k + 1] * 12 + [1, 0, -7, 2**31 - 1]))
        w, h = draw(st.sampled_from([(1226, 370)] * 6 + [(2452, 740), (613, 185), (0, 0), (2**63, 5), (2**64 - 1, 2**64 - 1)]))
        params = [draw(st.floats(100, 3000)), draw(st.floats(0, 2000)), draw(st.floats(0, 2000))]
        params = (params + [draw(number) if draw(st.integers(0, 4)) == 0 else 0.0 for _ in range(n_params)])[:max(n_params, 0)]
        if draw(st.integers(0, 5)) == 0 and params:
            params[draw(st.integers(0, len(params) - 1))] = draw(number)
        cams.append(struct.pack("<iiQQ", cam_id, model_id, w, h) + struct.pack(f"<{len(params)}d", *params))
    count = draw(st.sampled_from([len(cams)] * 12 + [0, len(cams) + 1, 2**32, 2**64 - 1]))
    data = bytearray(struct.pack("<Q", count) + b"".join(cams))
    if draw(st.integers(0, 7)) == 0:
        data = data[:draw(st.integers(0, len(data)))]
    for _ in range(draw(st.sampled_from([0] * 6 + [1, 4]))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    return bytes(data)


@given(st.one_of(cameras_bin(), cameras_bin(), cameras_bin(), st.binary(max_size=200)), st.sampled_from(["cameras.bin", "my_cameras.bin", "cameras.bin+model"]),
       st.integers(1, 4), st.sampled_from(SIZES))
@fuzz_settings(examples_scale=0.5)
def test_binary_cameras_bin(data, name, n, sizes):
    with scratch() as d:
        path = d / name.replace("+model", "")
        path.write_bytes(data)
        if name.endswith("+model"):  # beside an (empty) model: read as a whole reconstruction
            for other in ("images.bin", "points3D.bin"):
                (d / other).write_bytes(struct.pack("<Q", 0))
        read_and_check(path, n, sizes)
