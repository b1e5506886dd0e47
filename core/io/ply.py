"""Coloured point clouds as binary little-endian PLY, which every viewer (MeshLab, CloudCompare) opens."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write (N, 3) points with (N, 3) uint8 colours (grey when None); non-finite points are left out."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if colors is None:
        colors = np.full((len(points), 3), 128, np.uint8)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(colors) != len(points):
        raise ValueError(f"{len(points)} points but {len(colors)} colours")
    keep = np.all(np.isfinite(points), axis=1)
    v = np.empty(int(keep.sum()), dtype=_VERTEX)
    for k, name in enumerate("xyz"):
        v[name] = points[keep, k]
    for k, name in enumerate(("red", "green", "blue")):
        v[name] = np.clip(colors[keep, k], 0, 255)
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by Linea\n"
              f"element vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(v.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 and colours (N, 3) uint8 of a PLY written by `write_ply`."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: only binary little-endian PLY is supported")
    n = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    props = [line.split()[-1] for line in header if line.startswith("property")]
    if props != list(_VERTEX.names):
        raise InputError(f"{path}: expected vertex properties {list(_VERTEX.names)}, found {props}")
    v = np.frombuffer(data, dtype=_VERTEX, count=n, offset=end + len(b"end_header\n"))
    return np.stack([v["x"], v["y"], v["z"]], axis=1), np.stack([v["red"], v["green"], v["blue"]], axis=1)
