"""The images of a folder, in the order a sequence was shot, and a pixel reader.

Sequential pairing and the R4 cover assume that neighbouring names are
neighbouring views, so names are sorted naturally (frame2 < frame10).
Anything that is not a usable JPEG/PNG/TIFF is skipped with a warning that
names it, so one bad file never stops a run.

EXIF orientation is honoured (PIL `ImageOps.exif_transpose`): sizes and
pixels are those of the upright image, so keypoints, intrinsics and the
exported cameras all live in the frame the user sees. It costs nothing for
images without the tag, which is nearly all of them.
"""

from __future__ import annotations

import hashlib
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from ..errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
# pictures in formats Linea does not read: leaving them out is worth a warning; other files
# (a calibration file, poses, a licence) are companions of the images and only logged
OTHER_PICTURE_SUFFIXES = (".heic", ".heif", ".avif", ".webp", ".bmp", ".gif", ".jp2", ".exr", ".dng", ".cr2", ".cr3",
                          ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
MIN_IMAGES = 3
_ORIENTATION_TAG = 274
_TRANSPOSED = (5, 6, 7, 8)  # EXIF orientations that swap width and height


def _some(names: list[str], k: int = 10) -> str:
    return ", ".join(names[:k]) + (f" and {len(names) - k} more" if len(names) > k else "")


def natural_key(name: str) -> list:
    """Sort key that orders digit runs by value: frame2 < frame10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


@dataclass(frozen=True)
class ImageSet:
    """The usable images of one folder, naturally sorted."""

    folder: Path
    names: tuple[str, ...]
    paths: tuple[Path, ...]
    sizes: np.ndarray  # (n, 2) width, height of the upright image
    skipped: tuple[str, ...] = field(default=())  # file names left out, each with a warning

    def __len__(self) -> int:
        return len(self.names)

    def fingerprint(self) -> list[list]:
        """Name, byte size and modification time of each image: what a cache must match."""
        out = []
        for name, p in zip(self.names, self.paths):
            st = p.stat()
            out.append([name, int(st.st_size), int(st.st_mtime_ns)])
        return out


def _probe(path: Path) -> tuple[int, int]:
    """Upright (width, height) of a readable image; raises on corrupt or truncated files.

    JPEGs are decoded in draft mode (1/8 scale DCT), which still reads every
    entropy-coded byte and so catches truncation, at a fraction of the cost.
    PNG/TIFF use PIL's `verify`, which checks the chunk structure and CRCs.
    """
    with Image.open(path) as im:
        w, h = im.size
        fmt = im.format
        if fmt not in ("JPEG", "MPO", "PNG", "TIFF"):
            raise ValueError(f"unsupported format {fmt}")
        orientation = im.getexif().get(_ORIENTATION_TAG, 1)
        if fmt in ("JPEG", "MPO"):
            im.draft("L", (max(1, w // 8), max(1, h // 8)))
            im.load()
        elif fmt != "PNG":  # PIL has no cheap integrity check for TIFF
            im.load()
    if fmt == "PNG":
        with Image.open(path) as im:  # verify must come straight after open
            im.verify()
    if w <= 0 or h <= 0:
        raise ValueError("empty image")
    return (h, w) if orientation in _TRANSPOSED else (w, h)


def _digest(path: Path) -> bytes:
    """BLAKE2 of the file's bytes: finds exact copies (re-encoded near-copies are caught later, by parallax)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.digest()


def list_images(folder: str | Path, min_images: int = MIN_IMAGES) -> ImageSet:
    """The JPEG/PNG/TIFF images of `folder` (any case of extension), naturally sorted.

    Other files, images that cannot be read and exact copies of an earlier
    image are skipped with a warning.
    Raises InputError when the folder is missing or holds fewer than
    `min_images` usable images.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    entries = sorted((p for p in folder.iterdir() if p.is_file()), key=lambda p: natural_key(p.name))
    names, paths, sizes, skipped = [], [], [], []
    seen: dict[bytes, str] = {}
    others = [p.name for p in entries if p.suffix.lower() not in IMAGE_SUFFIXES]
    pictures = [n for n in others if Path(n).suffix.lower() in OTHER_PICTURE_SUFFIXES]
    if pictures:
        log.warning("%s: skipping %d picture(s) in formats Linea does not read (convert them to JPEG, PNG or "
                    "TIFF): %s", folder, len(pictures), _some(pictures))
    if len(others) > len(pictures):
        log.info("%s: ignoring %d file(s) that are not images: %s", folder, len(others) - len(pictures),
                 _some([n for n in others if n not in pictures]))
    skipped.extend(others)
    for p in entries:
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        try:
            if p.stat().st_size == 0:
                raise ValueError("zero bytes")
            size = _probe(p)
        except Exception as e:  # PIL raises many types for broken files
            log.warning("%s: skipping unreadable image %s (%s)", folder, p.name, e)
            skipped.append(p.name)
            continue
        digest = _digest(p)
        if digest in seen:  # a copy adds no view, only a zero-baseline pair
            log.warning("%s: skipping %s, a byte-for-byte copy of %s", folder, p.name, seen[digest])
            skipped.append(p.name)
            continue
        seen[digest] = p.name
        names.append(p.name)
        paths.append(p)
        sizes.append(size)
    if not names:
        raise InputError(f"{folder}: no readable JPEG/PNG/TIFF images in this folder")
    if len(names) < min_images:
        raise InputError(f"{folder}: only {len(names)} readable image(s); structure from motion needs at least {min_images}")
    return ImageSet(folder, tuple(names), tuple(paths), np.array(sizes, dtype=float).reshape(-1, 2), tuple(skipped))


def _to_uint8(im: Image.Image) -> Image.Image:
    """8-bit version of 16-bit or float images (scaled, not clipped)."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        top = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
        if im.mode == "F":
            top = max(float(a.max()), 1e-12)
        return Image.fromarray(np.clip(a * (255.0 / top), 0, 255).astype(np.uint8), "L")
    return im


def read_image(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Upright pixels of one image: grey (h, w) uint8 for SIFT and colour (h, w, 3) uint8.

    Raises InputError naming the file when it cannot be decoded.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im)
            im = _to_uint8(im)
            if im.mode == "L":
                grey = np.asarray(im)
                rgb = np.repeat(grey[..., None], 3, axis=2)
            else:
                rgb_im = im.convert("RGB")
                rgb = np.asarray(rgb_im)
                grey = np.asarray(rgb_im.convert("L"))
    except Exception as e:
        raise InputError(f"{path}: cannot read image ({e})") from None
    return grey, rgb


def sample_colors(rgb: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(k, 3) uint8 colour of the pixel nearest to each point (x, y), clamped to the image."""
    h, w = rgb.shape[:2]
    x = np.clip(np.rint(xy[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.rint(xy[:, 1]).astype(int), 0, h - 1)
    return rgb[y, x].astype(np.uint8)
