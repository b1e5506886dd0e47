"""Intrinsics from the calibration files users already have.

Accepted: a KITTI `calib.txt` (a `P0:` line, or bare lines of 12 numbers
whose first line is P0; K is the left 3x3 of P0), a 3x3 `K.txt`, and a COLMAP
cameras file (`cameras.txt`, or `cameras.bin` read through pycolmap). Linea
works with pinhole intrinsics; COLMAP distortion is dropped with a warning.

All K use Linea's pixel convention, where the centre of the top-left pixel is
(0, 0) (as KITTI and OpenCV). COLMAP puts it at (0.5, 0.5), so principal
points read from COLMAP files are shifted by -0.5.
"""

from __future__ import annotations

import logging
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel coordinate = Linea pixel coordinate + 0.5

# COLMAP model name -> (indices of fx, fy, cx, cy in params, number of params)
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ((0, 0, 1, 2), 3),
    "PINHOLE": ((0, 1, 2, 3), 4),
    "SIMPLE_RADIAL": ((0, 0, 1, 2), 4),
    "RADIAL": ((0, 0, 1, 2), 5),
    "OPENCV": ((0, 1, 2, 3), 8),
}


def K_from_focal(f: float | np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(n, 3, 3) intrinsics with focal `f` (scalar or per image) and the principal point at each image centre."""
    sizes = np.asarray(sizes, dtype=float).reshape(-1, 2)
    f = np.broadcast_to(np.asarray(f, dtype=float), (len(sizes),))
    if not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise InputError(f"focal length must be a positive number of pixels, got {f[0] if f.size else f}")
    K = np.zeros((len(sizes), 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = f
    K[:, :2, 2] = (sizes - 1.0) / 2.0  # centre of the pixel grid in the (0, 0)-at-pixel-centre convention
    K[:, 2, 2] = 1.0
    return K


def _numbers(path: Path, line_no: int, tokens: list[str]) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise InputError(f"{path}: line {line_no}: {bad!r} is not a number") from None


def _is_number(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _check_K(path: Path, K: np.ndarray, what: str = "K") -> np.ndarray:
    if not np.all(np.isfinite(K)):
        raise InputError(f"{path}: {what} holds NaN or Inf")
    if abs(K[2, 2]) < 1e-12:
        raise InputError(f"{path}: {what} has K[2,2] = 0")
    with np.errstate(over="ignore"):
        K = K / K[2, 2]  # before the checks: K[2,2] < 0 flips the focal lengths' signs, a tiny one overflows
    if not np.all(np.isfinite(K)):
        raise InputError(f"{path}: {what} holds values too large for an intrinsics matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: {what} has a non-positive focal length (fx={K[0, 0]:g}, fy={K[1, 1]:g})")
    if np.any(np.abs(K[1, 0]) > 1e-9) or np.any(np.abs(K[2, :2]) > 1e-9):
        raise InputError(f"{path}: {what} is not upper triangular, so it is not an intrinsics matrix")
    if not np.all(np.isfinite(np.linalg.inv(K))):
        raise InputError(f"{path}: {what} cannot be inverted (focal length fx={K[0, 0]:g}, fy={K[1, 1]:g})")
    return K


def _content_lines(text: str) -> list[tuple[int, list[str]]]:
    out = []
    for k, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if line:
            out.append((k, line.replace(",", " ").split()))
    return out


def _read_kitti(path: Path, lines) -> np.ndarray:
    """K from P0 of a KITTI calib file (labelled `P0:` or bare first line)."""
    labelled = [(k, t) for k, t in lines if t[0].endswith(":")]
    if labelled:
        p0 = [(k, t[1:]) for k, t in labelled if t[0] in ("P0:", "P_rect_00:", "P2:")]
        if not p0:
            raise InputError(f"{path}: no P0: line (found {', '.join(t[0] for _, t in labelled)})")
        k, tokens = p0[0]
    else:
        k, tokens = lines[0]
    vals = _numbers(path, k, tokens)
    if len(vals) != 12:
        raise InputError(f"{path}: line {k}: P0 needs 12 numbers, found {len(vals)}")
    P = np.array(vals).reshape(3, 4)
    M = P[:, :3]
    # KITTI rectified P0 is K [I | 0]; P1.. carry a baseline in the last column, never a rotation.
    return _check_K(path, M, "the left 3x3 of P0")


def _read_K_txt(path: Path, lines) -> np.ndarray:
    vals = [v for k, ts in lines for v in _numbers(path, k, ts)]  # per line: the message names the right line
    return _check_K(path, np.array(vals).reshape(3, 3))


def _colmap_K(path: Path, model: str, params: np.ndarray, cam_id, width=None, height=None) -> np.ndarray:
    if model not in _COLMAP_MODELS:
        raise InputError(f"{path}: camera {cam_id}: model {model} is not supported (use one of {', '.join(_COLMAP_MODELS)})")
    (ifx, ify, icx, icy), n_params = _COLMAP_MODELS[model]
    if len(params) != n_params:
        raise InputError(f"{path}: camera {cam_id}: {model} needs {n_params} parameters, found {len(params)}")
    K = np.array([[params[ifx], 0.0, params[icx] - COLMAP_PIXEL_OFFSET],
                  [0.0, params[ify], params[icy] - COLMAP_PIXEL_OFFSET],
                  [0.0, 0.0, 1.0]])
    K = _check_K(path, K, f"camera {cam_id}")
    extra = np.asarray(params[4:] if model in ("PINHOLE", "OPENCV") else params[3:], float)
    if model in ("SIMPLE_RADIAL", "RADIAL", "OPENCV") and np.any(np.abs(extra) > 0):
        log.warning("%s: camera %s (%s) has non-zero distortion %s; Linea ignores distortion and uses only the pinhole part",
                    path, cam_id, model, np.array2string(extra, precision=4))
    return K


def _check_size(path: Path, cam_id, w: float, h: float) -> None:
    """A camera's width and height: whole positive numbers of pixels (int() of NaN or Inf would raise)."""
    if not all(np.isfinite(v) and v >= 1 and v == int(v) for v in (w, h)):
        raise InputError(f"{path}: camera {cam_id}: width and height must be positive whole numbers of pixels, got {w:g} x {h:g}")


def _read_colmap_txt(path: Path, lines) -> tuple[list[np.ndarray], list[tuple[int, int] | None]]:
    Ks, sizes = [], []
    for k, t in lines:
        if len(t) < 4:
            raise InputError(f"{path}: line {k}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        cam_id, model = t[0], t[1].upper()
        nums = _numbers(path, k, [t[2], t[3]] + t[4:])
        w, h, params = nums[0], nums[1], np.array(nums[2:])
        _check_size(path, cam_id, w, h)
        Ks.append(_colmap_K(path, model, params, cam_id))
        sizes.append((int(w), int(h)))
    return Ks, sizes


def _read_colmap_bin(path: Path) -> tuple[list[np.ndarray], list[tuple[int, int] | None]]:
    """cameras.bin through pycolmap: beside images.bin/points3D.bin as they are, or alone via a scratch folder."""
    import pycolmap

    folder = path.parent
    try:
        if all((folder / f).exists() for f in ("images.bin", "points3D.bin")) and path.name == "cameras.bin":
            rec = pycolmap.Reconstruction(str(folder))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                shutil.copyfile(path, Path(tmp) / "cameras.bin")
                for name in ("images.bin", "points3D.bin"):
                    (Path(tmp) / name).write_bytes(struct.pack("<Q", 0))
                rec = pycolmap.Reconstruction()
                rec.read_binary(tmp)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{path}: not a COLMAP cameras.bin that pycolmap can read ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    Ks, sizes = [], []
    for cam_id in sorted(rec.cameras):
        cam = rec.cameras[cam_id]
        _check_size(path, cam_id, float(cam.width), float(cam.height))
        Ks.append(_colmap_K(path, cam.model.name, np.asarray(cam.params, float), cam_id))
        sizes.append((int(cam.width), int(cam.height)))
    if not Ks:
        raise InputError(f"{path}: holds no cameras")
    return Ks, sizes


_OTHER_COLMAP_MODELS = {"FULL_OPENCV", "OPENCV_FISHEYE", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                        "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE"}


def _looks_colmap(lines) -> bool:
    """A COLMAP cameras.txt line: CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]."""
    t = lines[0][1]
    return len(t) >= 4 and (t[1].upper() in _COLMAP_MODELS or t[1].upper() in _OTHER_COLMAP_MODELS)


def read_calibration(path: str | Path, n_images: int, sizes: np.ndarray | None = None) -> np.ndarray:
    """(n_images, 3, 3) intrinsics from a calibration file, one K shared or one per image.

    A COLMAP file with one camera is shared by all images; with `n_images`
    cameras they are assigned in camera-id order. When a COLMAP camera's
    size differs from the images' `sizes` with the same aspect ratio, K is
    rescaled (calibrated at another resolution). Raises InputError naming the
    file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    cam_sizes: list | None = None
    if path.suffix.lower() == ".bin":
        Ks, cam_sizes = _read_colmap_bin(path)
    else:
        try:
            text = path.read_text(encoding="utf-8-sig")  # not the locale's encoding; Windows editors add a BOM
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a text calibration file (use a .bin name for COLMAP binary)") from None
        lines = _content_lines(text)
        if not lines:
            raise InputError(f"{path}: calibration file is empty")
        if _looks_colmap(lines):
            Ks, cam_sizes = _read_colmap_txt(path, lines)
        elif any(t[0].endswith(":") for _, t in lines) or len(lines[0][1]) == 12:
            Ks = [_read_kitti(path, lines)]
        else:
            n_numbers = sum(len(t) for _, t in lines)
            if n_numbers != 9:
                raise InputError(f"{path}: not a calibration file Linea knows: expected 9 numbers (3x3 K), "
                                 f"lines of 12 (KITTI P0), or COLMAP cameras; found {n_numbers} numbers on {len(lines)} lines")
            Ks = [_read_K_txt(path, lines)]
    if len(Ks) == 1:
        K = np.repeat(Ks[0][None], n_images, axis=0)
        cam_sizes = None if cam_sizes is None else cam_sizes * n_images
    elif len(Ks) == n_images:
        log.warning("%s: %d cameras, assigned to the images in camera-id order", path, len(Ks))
        K = np.stack(Ks)
    else:
        raise InputError(f"{path}: {len(Ks)} cameras for {n_images} images; give one shared camera or one per image")
    if sizes is not None:
        sizes = np.asarray(sizes, float).reshape(-1, 2)
        if cam_sizes is not None:
            K = _rescale_to(path, K, np.array(cam_sizes, float), sizes)
        off = (K[:, 0, 2] < -0.5) | (K[:, 0, 2] > sizes[:, 0]) | (K[:, 1, 2] < -0.5) | (K[:, 1, 2] > sizes[:, 1])
        if np.any(off):
            log.warning("%s: the principal point lies outside %d image(s); is this the right calibration?", path, int(off.sum()))
    return K


def _rescale_to(path: Path, K: np.ndarray, cam_sizes: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """K calibrated at `cam_sizes` moved to `sizes` (same aspect ratio), else an InputError."""
    if np.allclose(cam_sizes, sizes):
        return K
    s = sizes / cam_sizes
    if np.any(np.abs(s[:, 0] - s[:, 1]) > 0.01 * s[:, 0]):
        i = int(np.flatnonzero(np.abs(s[:, 0] - s[:, 1]) > 0.01 * s[:, 0])[0])
        raise InputError(f"{path}: camera size {cam_sizes[i, 0]:.0f}x{cam_sizes[i, 1]:.0f} does not match image size "
                         f"{sizes[i, 0]:.0f}x{sizes[i, 1]:.0f}")
    log.warning("%s: calibration made at another resolution; rescaling K to the image size", path)
    K = K.copy()
    with np.errstate(over="ignore"):
        K[:, 0, :] *= s[:, 0, None]
        K[:, 1, :] *= s[:, 1, None]
    # keep pixel-centre convention: (x + 0.5) scales, not x
    K[:, 0, 2] += 0.5 * (s[:, 0] - 1.0)
    K[:, 1, 2] += 0.5 * (s[:, 1] - 1.0)
    if not np.all(np.isfinite(K)) or not np.all(np.isfinite(np.linalg.inv(K))):
        raise InputError(f"{path}: rescaled to the image size, K is no longer a usable intrinsics matrix")
    return K
