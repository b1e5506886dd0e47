"""Reference camera poses that photo sets ship with, read into Linea's convention (camera from world, centres).

Three layouts are recognised, the first one found wins:

- Strecha's `.camera` files in a `gt_dense_cameras/` folder beside the images
  (lines 5-7 R, camera to world; line 8 the centre; P = K [R^T | -R^T C]);
- Middlebury's `*_par.txt` in the image folder (a count, then per image: name,
  K, R, t with P = K [R | t]);
- a COLMAP model (`cameras`, `images`, `points3D`, .bin or .txt) in
  `reference/` inside the image folder or `sparse/0/` beside it: the usual
  answer for a user's own set that COLMAP once reconstructed.

Images the reference does not name get NaN, and are left out of the error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_reference(images: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(R (n, 3, 3), C (n, 3), where it came from) for the images `names` in `images`, or None."""
    images = Path(images)
    poses = {}
    source = None
    strecha = images.parent / "gt_dense_cameras"
    par = sorted(images.glob("*_par.txt"))
    colmap = next((d for d in (images / "reference", images.parent / "sparse" / "0")
                   if (d / "images.bin").is_file() or (d / "images.txt").is_file()), None)
    if strecha.is_dir():
        poses, source = _strecha(strecha), str(strecha)
    elif par:
        poses, source = _middlebury(par[0]), str(par[0])
    elif colmap is not None:
        poses, source = _colmap(colmap), str(colmap)
    R = np.full((len(names), 3, 3), np.nan)
    C = np.full((len(names), 3), np.nan)
    for i, name in enumerate(names):
        if name in poses:
            R[i], C[i] = poses[name]
    if not np.isfinite(C).all(axis=1).any():
        return None
    return R, C, source


def _strecha(folder: Path) -> dict:
    out = {}
    for f in sorted(folder.glob("*.camera")):
        rows = [list(map(float, line.split())) for line in f.read_text().splitlines() if line.strip()]
        R_world = np.array(rows[4:7])  # camera to world
        out[f.name[: -len(".camera")]] = (R_world.T, np.array(rows[7]))
    return out


def _middlebury(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines()[1:]:
        parts = line.split()
        if len(parts) != 22:
            continue
        v = np.array(parts[1:], float)
        R, t = v[9:18].reshape(3, 3), v[18:21]
        out[parts[0]] = (R, -R.T @ t)
    return out


def _colmap(folder: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    out = {}
    for img in rec.images.values():
        if img.has_pose:
            pose = img.cam_from_world()
            R = pose.rotation.matrix()
            out[img.name] = (R, -R.T @ np.asarray(pose.translation))
    return out


def median_spacing(C: np.ndarray) -> float:
    """The median distance from a camera to its nearest neighbour: the set's typical baseline."""
    C = C[np.isfinite(C).all(axis=1)]
    if len(C) < 2:
        return float("nan")
    d = np.linalg.norm(C[:, None] - C[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))
