"""SIFT keypoints, descriptors and keypoint colours: one pure function per image.

Two extractors, same output:
- "opencv": cv2.SIFT with precise upscaling (without it OpenCV shifts every
  keypoint by +0.25 px, measured here on synthetic blobs);
- "pycolmap": COLMAP's SIFT (VLFeat based), the extractor the peers use.
Descriptors are stored as COLMAP does: RootSIFT (L1-normalise, square root),
scaled by 512 into uint8, so both extractors match the same way and a cache
database holds them as COLMAP would.

Images larger than `max_image_size` on the long side are downscaled for
extraction; keypoints are mapped back to full-resolution pixels. Keypoints
use Linea's pixel convention (top-left pixel centre at (0, 0)).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..io.images import read_image, sample_colors

BACKENDS = ("opencv", "pycolmap")


@dataclass(frozen=True)
class FeatureOptions:
    """What a feature cache must agree on. Defaults chosen by tests/frontend/bench_features.py."""

    backend: str = "opencv"
    max_image_size: int = 3200  # long side, pixels; larger images are downscaled for extraction
    max_features: int = 8192
    peak_threshold: float | None = None  # None: the backend's own default contrast threshold

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"feature backend must be one of {', '.join(BACKENDS)}, not {self.backend!r}")
        if self.max_image_size < 64 or self.max_features < 16:
            raise ValueError("max_image_size must be >= 64 and max_features >= 16")

    def fingerprint(self) -> dict:
        return asdict(self)


@dataclass
class Features:
    """One image's features, in full-resolution pixels."""

    keypoints: np.ndarray  # (k, 2) float64 x, y
    scale_orientation: np.ndarray  # (k, 2) float32 scale (px) and orientation (rad), as COLMAP stores them
    descriptors: np.ndarray  # (k, 128) uint8 RootSIFT * 512
    colors: np.ndarray  # (k, 3) uint8
    size: tuple[int, int]  # width, height


def _root_sift_uint8(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.clip(np.rint(512.0 * np.sqrt(d)), 0, 255).astype(np.uint8)


def _resize(grey: np.ndarray, max_size: int) -> tuple[np.ndarray, float]:
    import cv2

    h, w = grey.shape
    s = max(h, w) / float(max_size)
    if s <= 1.0:
        return grey, 1.0
    small = cv2.resize(grey, (max(1, int(round(w / s))), max(1, int(round(h / s)))), interpolation=cv2.INTER_AREA)
    return small, w / small.shape[1]


def _opencv(grey: np.ndarray, o: FeatureOptions):
    import cv2

    kw = {} if o.peak_threshold is None else {"contrastThreshold": o.peak_threshold * 3}
    sift = cv2.SIFT_create(nfeatures=o.max_features, enable_precise_upscale=True, **kw)
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps:
        return np.zeros((0, 2)), np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    so = np.array([[k.size / 2.0, np.radians(k.angle)] for k in kps], dtype=np.float32)
    return xy, so, _root_sift_uint8(desc)


_PYCOLMAP_EXTRACTORS: dict = {}


def _pycolmap(grey: np.ndarray, o: FeatureOptions):
    import pycolmap

    key = (o.max_features, o.peak_threshold)
    fe = _PYCOLMAP_EXTRACTORS.get(key)
    if fe is None:
        opts = pycolmap.FeatureExtractionOptions()
        opts.num_threads = 1  # parallelism comes from the process pool
        opts.max_image_size = -1  # resizing is done here, the same way for both backends
        opts.sift.max_num_features = o.max_features
        if o.peak_threshold is not None:
            opts.sift.peak_threshold = o.peak_threshold
        fe = _PYCOLMAP_EXTRACTORS[key] = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
    kps, desc = fe.extract_from_uint8_array(np.ascontiguousarray(grey))
    m = pycolmap.keypoints_to_matrix(kps).astype(np.float64)  # x, y, scale, orientation; COLMAP pixels
    d = np.asarray(desc.data, dtype=np.uint8)
    if len(m) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    return m[:, :2] - 0.5, m[:, 2:4].astype(np.float32), d


def extract_from_array(grey: np.ndarray, rgb: np.ndarray | None, options: FeatureOptions = FeatureOptions()) -> Features:
    """Features of an image already in memory (grey (h, w) uint8, colour (h, w, 3) uint8 or None)."""
    small, s = _resize(grey, options.max_image_size)
    fn = _opencv if options.backend == "opencv" else _pycolmap
    xy, so, desc = fn(small, options)
    if len(xy) > options.max_features:  # COLMAP caps detections, not orientations: keep the largest scales
        keep = np.sort(np.argsort(-so[:, 0], kind="stable")[: options.max_features])
        xy, so, desc = xy[keep], so[keep], desc[keep]
    if s != 1.0:  # pixel centres scale: (x + 0.5) * s - 0.5
        xy = (xy + 0.5) * s - 0.5
        so = so.copy()
        so[:, 0] *= s
    h, w = grey.shape
    colors = sample_colors(rgb if rgb is not None else np.repeat(grey[..., None], 3, axis=2), xy)
    return Features(xy, so, desc, colors, (w, h))


def extract_features(path: str | Path, options: FeatureOptions = FeatureOptions()) -> Features:
    """Features of the image file at `path`: the per-image job of the process pool."""
    grey, rgb = read_image(path)
    return extract_from_array(grey, rgb, options)
