"""A COLMAP database's contents -> the verified viewing graph: the front end's stage for database input.

The database is read by `core.io.colmap_db`; what to trust is decided here.
A pair's stored two-view geometry is used when it fits the intrinsics the
run uses; otherwise (no geometry stored, a lens model that forced the
keypoints to be undistorted, or intrinsics the caller gave) its matches are
verified again with the same RANSAC as images (`estimate_pair`).

A pair is calibrated when every camera carries a trusted focal length
(`prior_focal_length`, which COLMAP sets for EXIF or user intrinsics and
clears for its 1.2*max(w,h) guess), or when the caller passes K.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..viewgraph import ViewGraph
from ..io.colmap_db import DatabaseContents, unit_matrix
from ..io.colmap_db import read_database as read_contents
from ..io.images import read_image, sample_colors
from ..parallel import parallel_map
from .twoview import estimate_pair

log = logging.getLogger(__name__)


def read_database(path: str | Path, K: np.ndarray | None = None, calibrated: bool | None = None,
                  min_inliers: int = 15, threshold_px: float = 1.0, images_dir: str | Path | None = None,
                  threads: int = 1, min_images: int = 3, progress=None, cancel=None) -> ViewGraph:
    """The ViewGraph of a COLMAP database holding keypoints and matches.

    Images are ordered by natural sort of their names. `K` (n, 3, 3), in that image order, overrides the
    database intrinsics (and forces a re-estimate of E on the stored inliers). `calibrated` overrides the
    prior_focal_length rule. With `images_dir`, keypoint colours are sampled from the images.
    """
    return graph_from_database(read_contents(path, min_images), K, calibrated, min_inliers, threshold_px,
                               images_dir, threads, progress, cancel)


def graph_from_database(db: DatabaseContents, K: np.ndarray | None = None, calibrated: bool | None = None,
                        min_inliers: int = 15, threshold_px: float = 1.0, images_dir: str | Path | None = None,
                        threads: int = 1, progress=None, cancel=None) -> ViewGraph:
    n = len(db.names)
    if K is not None:
        K = np.asarray(K, float).reshape(n, 3, 3)
        calibrated = True if calibrated is None else calibrated
    else:
        if calibrated is None:
            calibrated = bool(db.prior_focal.all())
        K = db.K
    use_db_E = calibrated and K is db.K  # E from the database only with the database's own intrinsics

    pairs, inliers, Fs, Es, putative, todo = [], [], [], [], [], []
    # two-view geometries when the database has any; else every raw match set is verified here
    candidates = db.geometries or {k: (v, None, None, None) for k, v in db.matches.items()}
    for (a, b), (m, Fc, Ec, config) in sorted(candidates.items()):
        if len(m) < min_inliers:
            continue
        F, E = db.pair_geometry(a, b, Fc, Ec, config, use_db_E)
        if calibrated and E is not None:
            F = np.linalg.inv(K[a]).T @ E @ np.linalg.inv(K[b])
        F, E = unit_matrix(F), unit_matrix(E)  # None too where a damaged blob overflows
        if F is None or (calibrated and E is None):
            todo.append((a, b, m))
            continue
        pairs.append((a, b))
        inliers.append(m)
        Fs.append(F)
        Es.append(E)
        putative.append(db.matches.get((a, b), m))
    if todo:
        log.info("%s: estimating the two-view geometry of %d pair(s)", db.path, len(todo))
        results = _verify(todo, db.keypoints, K if calibrated else None, threshold_px, threads, progress, cancel)
        for (a, b, m), res in zip(todo, results):
            if res is None:
                continue
            F, E, mask = res
            if mask.sum() < min_inliers:
                continue
            pairs.append((a, b))
            inliers.append(m[mask])
            Fs.append(F)
            Es.append(E)
            putative.append(db.matches.get((a, b), m))
    order = np.lexsort(np.array(pairs, dtype=int).reshape(-1, 2).T[::-1]) if pairs else np.zeros(0, int)
    pick = lambda seq: [seq[k] for k in order]  # noqa: E731
    colors = _colors(images_dir, db.names, db.keypoints) if images_dir is not None else None
    return ViewGraph(
        names=db.names,
        sizes=db.sizes,
        keypoints=db.keypoints,
        pairs=np.array(pick(pairs), dtype=int).reshape(-1, 2),
        inliers=pick(inliers),
        F=np.array(pick(Fs)).reshape(-1, 3, 3),
        K=K if calibrated else None,
        E=np.array(pick(Es)).reshape(-1, 3, 3) if calibrated else None,
        putative=pick(putative),
        colors=colors,
        info={"source": "colmap_db", "path": str(db.path), "verified_by": "database" if not todo else
              ("linea" if not db.geometries else "database+linea"), "image_ids": db.image_ids.tolist(),
              "n_pairs_tried": len(candidates)},
    )


def _verify(todo, keypoints, K, threshold_px, threads, progress, cancel):
    """estimate_pair over the given pairs, in a process pool when threads > 1."""
    args = [(keypoints[a][m[:, 0]], keypoints[b][m[:, 1]], None if K is None else K[a], None if K is None else K[b],
             threshold_px, 0.9999, a * 7919 + b) for a, b, m in todo]
    return parallel_map(estimate_pair, args, threads, progress=progress, cancel=cancel, message="verifying pairs")


def _colors(images_dir, names, keypoints):
    folder = Path(images_dir)
    out = []
    for name, kp in zip(names, keypoints):
        p = folder / name
        if not p.is_file():
            log.warning("%s: image %s not found; points stay uncoloured", folder, name)
            return None
        _, rgb = read_image(p)
        out.append(sample_colors(rgb, kp))
    return out
