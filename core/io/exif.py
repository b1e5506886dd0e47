"""Focal length in pixels from EXIF, so phone and camera photos run calibrated without a file.

Two sources, most precise first:
- FocalLength (mm) with FocalPlaneXResolution / FocalPlaneResolutionUnit:
  the sensor's pixel pitch, exact when present. The resolution refers to
  ExifImageWidth, so it is rescaled when the file was resized.
- FocalLengthIn35mmFilm. The 35 mm equivalent is defined through the
  diagonal (crop factor = 43.27 mm / sensor diagonal), so
  f_px = f35 * diag_px / 43.27. For 3:2 images this equals f35 / 36 * max(w, h);
  for 4:3 images it is closer to the truth (Sceaux castle, Kodak Z612:
  2865 px by the diagonal, 2753 px by the width rule, 2906 px calibrated).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from PIL import Image

log = logging.getLogger(__name__)

_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_X_RES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_EXIF_WIDTH = 0xA002
_EXIF_HEIGHT = 0xA003
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, micrometre
_DIAG_35MM = math.hypot(36.0, 24.0)


def _positive(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def focal_from_exif(path: str | Path) -> float | None:
    """Focal length in pixels of the upright image at `path`, or None when EXIF does not give it."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif()
            ifd = dict(exif.get_ifd(_EXIF_IFD))
    except Exception as e:
        log.debug("%s: no EXIF (%s)", path, e)
        return None
    tags = {**dict(exif), **ifd}
    f_mm = _positive(tags.get(_FOCAL_LENGTH))
    res = _positive(tags.get(_FOCAL_PLANE_X_RES))
    unit = tags.get(_FOCAL_PLANE_UNIT, 2)  # EXIF default is inches
    if f_mm and res and unit in _UNIT_MM:
        px_per_mm = res / _UNIT_MM[unit]
        ew, eh = _positive(tags.get(_EXIF_WIDTH)), _positive(tags.get(_EXIF_HEIGHT))
        scale = max(w, h) / max(ew, eh) if ew and eh else 1.0
        f = f_mm * px_per_mm * scale
        if 0.1 * max(w, h) < f < 20 * max(w, h):  # the plane resolution tag is often junk on phones
            return f
        log.debug("%s: implausible focal plane resolution, trying the 35 mm equivalent", path)
    f35 = _positive(tags.get(_FOCAL_35MM))
    if f35:
        return f35 * math.hypot(w, h) / _DIAG_35MM
    return None


def intrinsics_from_exif(paths, sizes) -> np.ndarray | None:
    """(n, 3, 3) K from EXIF focal lengths (principal point at the centre), or None unless every image has one."""
    from .calibration import K_from_focal

    f = [focal_from_exif(p) for p in paths]
    if any(v is None for v in f):
        missing = sum(v is None for v in f)
        if missing < len(f):
            log.warning("EXIF focal length missing in %d of %d images; running uncalibrated", missing, len(f))
        return None
    return K_from_focal(np.array(f, dtype=float), np.asarray(sizes, dtype=float))
