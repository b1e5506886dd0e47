"""COLMAP databases: the common ground where Linea and its peers get the very same matches.

Writing goes through pycolmap (so COLMAP 4 and GLOMAP accept the schema:
cameras, trivial rigs and frames, images, keypoints, matches, two-view
geometries), plus the old images columns that COLMAP 3.8 needs. Reading uses sqlite in read-only mode: a user's database is
never upgraded or touched, and databases of older COLMAP versions (no
rigs/frames tables) read the same way.

Conventions crossed here, in one place:
- pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), Linea
  at (0, 0); keypoints and principal points shift by 0.5;
- pairs: COLMAP's F and E for (image1, image2) satisfy x2^T F x1 = 0, Linea's
  x_i^T F x_j = 0 for (i, j); so F_colmap = T^-T F^T T^-1 with T the shift,
  and E_colmap = E^T.

Reading a database gives its contents (`DatabaseContents`); which pairs
are calibrated, and which need their two-view geometry estimated again, is
the front end's decision (`core.frontend.database`).
"""

from __future__ import annotations

import logging
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..viewgraph import ViewGraph
from .calibration import COLMAP_PIXEL_OFFSET
from .images import natural_key

log = logging.getLogger(__name__)

MAX_IMAGE_ID = 2147483647  # COLMAP's pair_id = id1 * MAX_IMAGE_ID + id2, id1 < id2
_T = np.array([[1.0, 0.0, COLMAP_PIXEL_OFFSET], [0.0, 1.0, COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]])  # Linea -> COLMAP pixels
_T_INV = np.linalg.inv(_T)

# two-view configurations (COLMAP enum values) whose inliers describe a baseline
_CALIBRATED, _UNCALIBRATED, _PLANAR, _PANORAMIC, _PLANAR_OR_PANORAMIC = 2, 3, 4, 5, 6
_USABLE_CONFIGS = {_CALIBRATED, _UNCALIBRATED, _PLANAR, _PLANAR_OR_PANORAMIC}
_REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")


def F_to_colmap(F: np.ndarray) -> np.ndarray:
    """Linea F (x_i^T F x_j = 0, Linea pixels) -> COLMAP F of (image1=i, image2=j)."""
    return _T_INV.T @ np.swapaxes(F, -1, -2) @ _T_INV


def F_from_colmap(Fc: np.ndarray) -> np.ndarray:
    """Inverse of `F_to_colmap`."""
    return _T.T @ np.swapaxes(Fc, -1, -2) @ _T


# ---------------------------------------------------------------------------
# writing


def _camera_for(K: np.ndarray | None, size, camera_model: str, camera_id: int):
    import pycolmap

    w, h = int(round(size[0])), int(round(size[1]))
    if K is not None:
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
        cam = pycolmap.Camera(camera_id=camera_id, model="PINHOLE", width=w, height=h, params=[fx, fy, cx, cy])
        cam.has_prior_focal_length = True
        return cam
    f, cx, cy = 1.2 * max(w, h), w / 2.0, h / 2.0
    params = {"SIMPLE_PINHOLE": [f, cx, cy], "SIMPLE_RADIAL": [f, cx, cy, 0.0], "PINHOLE": [f, f, cx, cy],
              "RADIAL": [f, cx, cy, 0.0, 0.0]}
    if camera_model not in params:
        raise ValueError(f"camera_model must be one of {', '.join(params)} for uncalibrated graphs")
    cam = pycolmap.Camera(camera_id=camera_id, model=camera_model, width=w, height=h, params=params[camera_model])
    cam.has_prior_focal_length = False
    return cam


def _camera_ids(K: np.ndarray | None, sizes: np.ndarray, shared: bool | None) -> np.ndarray:
    """Camera id (1-based) of each image: one shared camera when all intrinsics and sizes agree."""
    n = len(sizes)
    same = np.allclose(sizes, sizes[0]) and (K is None or np.allclose(K, K[0], rtol=1e-9, atol=1e-9))
    if shared is None:
        shared = same
    if shared and not same:
        raise ValueError("shared_camera=True needs equal sizes and intrinsics")
    return np.ones(n, dtype=int) if shared else np.arange(1, n + 1)


def open_new_database(path: str | Path, names, sizes: np.ndarray, K: np.ndarray | None,
                      camera_model: str = "SIMPLE_RADIAL", shared_camera: bool | None = None):
    """A fresh database (an existing file is replaced) holding cameras, trivial rigs, frames and images 1..n."""
    import pycolmap

    path = Path(path)
    for suffix in ("", "-wal", "-shm"):
        Path(str(path) + suffix).unlink(missing_ok=True)
    cam_ids = _camera_ids(K, np.asarray(sizes, float), shared_camera)
    rec = pycolmap.Reconstruction()
    for c in np.unique(cam_ids):
        i = int(np.flatnonzero(cam_ids == c)[0])
        rec.add_camera_with_trivial_rig(_camera_for(None if K is None else K[i], sizes[i], camera_model, int(c)))
    for i, name in enumerate(names):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=str(name), camera_id=int(cam_ids[i]), image_id=i + 1))
    db = pycolmap.Database.open(str(path))
    with pycolmap.DatabaseTransaction(db):
        for c in sorted(rec.cameras):
            db.write_camera(rec.cameras[c], use_camera_id=True)
        for r in sorted(rec.rigs):
            db.write_rig(rec.rigs[r], use_rig_id=True)
        for f in sorted(rec.frames):
            db.write_frame(rec.frames[f], use_frame_id=True)
        for i in sorted(rec.images):
            db.write_image(rec.images[i], use_image_id=True)
    return db


def write_features(db, keypoints: list[np.ndarray], descriptors: list[np.ndarray] | None = None,
                   scales: list[np.ndarray] | None = None) -> None:
    """Keypoints (Linea pixels) of images 1..n, with uint8 SIFT descriptors when given."""
    import pycolmap

    with pycolmap.DatabaseTransaction(db):
        for i, kp in enumerate(keypoints):
            xy = np.asarray(kp, np.float32).reshape(-1, 2) + np.float32(COLMAP_PIXEL_OFFSET)
            if scales is not None:  # x, y, scale, orientation: what COLMAP's own extractor writes
                xy = np.concatenate([xy, np.asarray(scales[i], np.float32).reshape(-1, 2)], axis=1)
            db.write_keypoints(i + 1, np.ascontiguousarray(xy))
            if descriptors is not None:
                d = np.ascontiguousarray(descriptors[i], dtype=np.uint8)
                db.write_descriptors(i + 1, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d))


def _relative_pose(E: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """cam2_from_cam1 of COLMAP's E (x2^T E x1 = 0) by cheirality on normalised inliers, or None."""
    import cv2
    import pycolmap

    if len(x1) < 5:
        return None
    n, R, t, _ = cv2.recoverPose(E, np.ascontiguousarray(x1, np.float64), np.ascontiguousarray(x2, np.float64), np.eye(3))
    if n == 0:
        return None
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t.ravel())


def write_pair(db, i: int, j: int, matches: np.ndarray | None, inliers: np.ndarray | None,
               F: np.ndarray | None, E: np.ndarray | None = None, xi_n: np.ndarray | None = None,
               xj_n: np.ndarray | None = None) -> None:
    """Putative matches and two-view geometry of Linea pair (i, j), i < j, as COLMAP images i+1, j+1.

    `inliers` None or empty writes a DEGENERATE geometry (tried, not verified).
    xi_n, xj_n are the normalised inlier coordinates, for the relative pose of E.
    """
    import pycolmap

    assert i < j
    if matches is not None:
        db.write_matches(i + 1, j + 1, np.ascontiguousarray(matches, np.uint32).reshape(-1, 2))
    tvg = pycolmap.TwoViewGeometry()
    Cfg = pycolmap.TwoViewGeometryConfiguration
    if inliers is None or len(inliers) == 0 or F is None:
        tvg.config = Cfg.DEGENERATE
    else:
        tvg.config = Cfg.CALIBRATED if E is not None else Cfg.UNCALIBRATED
        tvg.F = F_to_colmap(F)
        tvg.inlier_matches = np.ascontiguousarray(inliers, np.uint32).reshape(-1, 2)
        if E is not None:
            Ec = np.ascontiguousarray(E.T)
            tvg.E = Ec
            if xi_n is not None:
                pose = _relative_pose(Ec, xi_n, xj_n)
                if pose is not None:
                    tvg.cam2_from_cam1 = pose
    db.write_two_view_geometry(i + 1, j + 1, tvg)


_LEGACY_IMAGE_COLUMNS = ("prior_qw", "prior_qx", "prior_qy", "prior_qz", "prior_tx", "prior_ty", "prior_tz")


def add_legacy_columns(path: str | Path) -> None:
    """Give the images table the pose-prior columns of COLMAP <= 3.8, so Debian's colmap 3.8 reads the file.

    COLMAP 4 ignores the extra (empty) columns; checked with pycolmap 4.2
    (global_mapping) and colmap 3.8 (mapper) on the same file. Idempotent.
    """
    con = sqlite3.connect(str(path))
    try:
        have = {r[1] for r in con.execute("PRAGMA table_info(images)")}
        for col in _LEGACY_IMAGE_COLUMNS:
            if col not in have:
                con.execute(f"ALTER TABLE images ADD COLUMN {col} REAL")
        con.commit()
    finally:
        con.close()


def delete_pair(db, i: int, j: int) -> None:
    """Remove whatever a database holds for Linea pair (i, j), so it can be written again."""
    if db.exists_matches(i + 1, j + 1):
        db.delete_matches(i + 1, j + 1)
    if db.exists_two_view_geometry(i + 1, j + 1):
        db.delete_two_view_geometry(i + 1, j + 1)


def _normalised(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (x - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def write_database(graph: ViewGraph, path: str | Path, camera_model: str = "SIMPLE_RADIAL",
                   shared_camera: bool | None = None) -> Path:
    """A COLMAP database of `graph` that pycolmap, COLMAP and GLOMAP read.

    Calibrated images get PINHOLE cameras with K and a trusted focal length;
    uncalibrated ones `camera_model` (SIMPLE_RADIAL, COLMAP's default, or
    SIMPLE_PINHOLE...) with the guessed focal 1.2*max(w, h), untrusted. One
    camera is shared when every image has the same size (and K), unless
    `shared_camera` says otherwise. Putative matches (or the inliers when
    there are none) and the verified geometry of every pair are written.
    """
    path = Path(path)
    db = open_new_database(path, graph.names, graph.sizes, graph.K, camera_model, shared_camera)
    import pycolmap

    try:
        write_features(db, graph.keypoints)
        with pycolmap.DatabaseTransaction(db):
            for p, (i, j) in enumerate(graph.pairs):
                i, j = int(i), int(j)
                m = graph.inliers[p]
                put = graph.putative[p] if graph.putative is not None else m
                E = graph.E[p] if graph.calibrated else None
                xi_n = xj_n = None
                if E is not None:
                    xi_n = _normalised(graph.keypoints[i][m[:, 0]], graph.K[i])
                    xj_n = _normalised(graph.keypoints[j][m[:, 1]], graph.K[j])
                write_pair(db, i, j, put, m, graph.F[p], E, xi_n, xj_n)
    finally:
        db.close()
    add_legacy_columns(path)
    return path


# ---------------------------------------------------------------------------
# reading


@dataclass
class _Camera:
    model: str
    width: int
    height: int
    params: np.ndarray
    prior_focal: bool


def read_only_uri(path: Path) -> str:
    """An SQLite URI that opens `path` read-only; percent-encoded, since '#', '?' and '%' are legal in names."""
    return Path(path).resolve().as_uri() + "?mode=ro"


def _connect(path: Path) -> sqlite3.Connection:
    if not path.is_file():
        raise InputError(f"{path}: database not found")
    try:
        con = sqlite3.connect(read_only_uri(path), uri=True)
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except (sqlite3.DatabaseError, UnicodeDecodeError) as e:  # a damaged schema may not even decode
        raise InputError(f"{path}: not a COLMAP database ({e})") from None
    missing = [t for t in _REQUIRED_TABLES if t not in tables]
    if missing:
        con.close()
        raise InputError(f"{path}: not a COLMAP database, table(s) missing: {', '.join(missing)}")
    return con


def _blob(b, dtype, rows: int, cols: int, what: str, path: Path) -> np.ndarray:
    a = np.frombuffer(b if b is not None else b"", dtype=dtype)
    if a.size != rows * cols:
        raise InputError(f"{path}: {what} holds {a.size} values, expected {rows} x {cols}")
    return a.reshape(rows, cols)


def _mat3(b) -> np.ndarray | None:
    if b is None or len(b) != 72:
        return None
    m = np.frombuffer(b, np.float64).reshape(3, 3)
    return m.copy() if np.all(np.isfinite(m)) and np.any(m != 0) else None


def unit_matrix(m: np.ndarray | None) -> np.ndarray | None:
    """m scaled to unit Frobenius norm; None when it is None, zero, or overflows (finite but huge entries)."""
    if m is None:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        u = m / np.linalg.norm(m)
    return u if np.all(np.isfinite(u)) and np.any(u != 0) else None


def _read_cameras(con, path: Path) -> dict[int, _Camera]:
    import pycolmap

    cams = {}
    for cid, model, w, h, params, prior in con.execute(
            "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras"):
        try:
            name = pycolmap.CameraModelId(int(model)).name
        except Exception:
            raise InputError(f"{path}: camera {cid} has unknown model id {model}") from None
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise InputError(f"{path}: camera {cid} has an invalid image size {w!r} x {h!r}")
        p = np.frombuffer(params if isinstance(params, bytes) else b"", np.float64).copy()
        cams[int(cid)] = _Camera(name, w, h, p, bool(prior))
    return cams


def _pinhole(cam: _Camera, path: Path, cid: int) -> tuple[np.ndarray, bool]:
    """Linea K of a COLMAP camera, and whether it has distortion that keypoints must lose."""
    import pycolmap

    try:
        c = pycolmap.Camera(camera_id=cid, model=cam.model, width=cam.width, height=cam.height, params=cam.params)
        if not c.verify_params():  # the wrong number of parameters for the model
            raise ValueError
        fi, pi = c.focal_length_idxs(), c.principal_point_idxs()
        fx, fy = cam.params[fi[0]], cam.params[fi[-1]]
        cx, cy = cam.params[pi[0]], cam.params[pi[1]]
    except Exception:
        raise InputError(f"{path}: camera {cid} ({cam.model}) has {len(cam.params)} parameters that COLMAP does not accept") from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise InputError(f"{path}: camera {cid} has invalid intrinsics {cam.params}")
    K = np.array([[fx, 0, cx - COLMAP_PIXEL_OFFSET], [0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1.0]])
    extra = cam.params[c.extra_params_idxs()] if c.extra_params_idxs() else np.zeros(0)
    return K, bool(np.any(extra != 0))


def _undistort(cam: _Camera, cid: int, K: np.ndarray, x_colmap: np.ndarray, path: Path) -> np.ndarray:
    """Pinhole (Linea) pixels of distorted COLMAP pixels, through the camera model."""
    import pycolmap

    c = pycolmap.Camera(camera_id=cid, model=cam.model, width=cam.width, height=cam.height, params=cam.params)
    u = np.asarray(c.cam_from_img(np.ascontiguousarray(x_colmap, np.float64)))
    if not np.all(np.isfinite(u)):
        raise InputError(f"{path}: camera {cid} ({cam.model}): its distortion parameters {cam.params} cannot be inverted "
                         f"at {int(np.count_nonzero(~np.isfinite(u).all(axis=1)))} keypoint(s)")
    return u * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]


@dataclass
class DatabaseContents:
    """What a COLMAP database holds, in Linea's conventions: images in natural order, pinhole keypoints
    (undistorted where the camera has a lens model) in Linea pixels, pairs oriented i < j."""

    path: Path
    image_ids: np.ndarray  # (n,) COLMAP image ids
    names: list[str]
    sizes: np.ndarray  # (n, 2)
    K: np.ndarray  # (n, 3, 3) the cameras' pinhole intrinsics
    prior_focal: np.ndarray  # (n,) bool: the camera's focal length is trusted (EXIF or the user's)
    distorted: np.ndarray  # (n,) bool: keypoints were undistorted
    keypoints: list[np.ndarray]
    matches: dict  # (i, j) -> (m, 2) raw matches
    geometries: dict  # (i, j) -> (inliers, F_colmap, E_colmap, config): usable two-view geometries

    def pair_geometry(self, a: int, b: int, Fc, Ec, config, use_E: bool):
        """(F, E) of a stored two-view geometry in Linea's convention; F is None where it must be re-fitted
        (keypoints undistorted), E None unless `use_E` and the pair was calibrated."""
        F = F_from_colmap(Fc) if (Fc is not None and not (self.distorted[a] or self.distorted[b])) else None
        E = Ec.T.copy() if (Ec is not None and use_E and config == _CALIBRATED) else None
        return F, E


def read_database(path: str | Path, min_images: int = 3) -> DatabaseContents:
    """The contents of a COLMAP database holding keypoints and matches; no geometry is computed here
    (`core.frontend.database` turns the contents into a viewing graph)."""
    path = Path(path)
    con = _connect(path)
    try:
        cams, ids, names, cam_of, kp_raw, matches, tvgs = _read_tables(con, path, min_images)
    except (sqlite3.Error, ValueError, TypeError, OverflowError) as e:
        # SQLite stores whatever a damaged or foreign writer put in a column (text in an id, NULL blobs)
        raise InputError(f"{path}: malformed COLMAP database ({type(e).__name__}: {e})") from None
    finally:
        con.close()
    n = len(ids)
    if not matches and not tvgs:
        raise InputError(f"{path}: the database holds keypoints but no matches; run matching first")
    sizes = np.array([[cams[c].width, cams[c].height] for c in cam_of], dtype=float)
    K_db, distorted = np.zeros((n, 3, 3)), np.zeros(n, bool)
    for k, c in enumerate(cam_of):
        K_db[k], distorted[k] = _pinhole(cams[c], path, c)
    keypoints = []
    for k, c in enumerate(cam_of):
        if distorted[k] and len(kp_raw[k]):
            keypoints.append(_undistort(cams[c], c, K_db[k], kp_raw[k], path))
        else:
            keypoints.append(kp_raw[k] - COLMAP_PIXEL_OFFSET)
    if distorted.any():
        log.warning("%s: %d image(s) have lens distortion; keypoints are undistorted and F is re-fitted",
                    path, int(distorted.sum()))
    prior = np.array([bool(cams[c].prior_focal) for c in cam_of])
    return DatabaseContents(path, ids, names, sizes, K_db, prior, distorted, keypoints, matches, tvgs)


def _read_tables(con, path: Path, min_images: int):
    """Cameras, images (natural order), keypoints, matches and two-view geometries, checked for consistency."""
    cams = _read_cameras(con, path)
    rows = list(con.execute("SELECT image_id, name, camera_id FROM images"))
    if len(rows) < min_images:
        raise InputError(f"{path}: {len(rows)} image(s); structure from motion needs at least {min_images}")
    rows.sort(key=lambda r: natural_key(r[1]))
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    names = [r[1] for r in rows]
    cam_of = [int(r[2]) for r in rows]
    bad = [c for c in cam_of if c not in cams]
    if bad:
        raise InputError(f"{path}: image(s) refer to camera id(s) {sorted(set(bad))} that the cameras table lacks")
    index = {int(i): k for k, i in enumerate(ids)}
    n = len(ids)
    kp_raw: list[np.ndarray | None] = [None] * n
    for iid, r, c, data in con.execute("SELECT image_id, rows, cols, data FROM keypoints"):
        if int(iid) not in index:
            raise InputError(f"{path}: keypoints for image id {iid}, which is not in the images table")
        if r and c not in (2, 4, 6):
            raise InputError(f"{path}: keypoints of image {iid} have {c} columns (expected 2, 4 or 6)")
        kp_raw[index[int(iid)]] = _blob(data, np.float32, r, c, f"keypoints of image {iid}", path)[:, :2].astype(np.float64) if r else np.zeros((0, 2))
    bad = [names[k] for k, x in enumerate(kp_raw) if x is not None and not np.all(np.isfinite(x))]
    if bad:
        raise InputError(f"{path}: keypoints with NaN or Inf coordinates in {', '.join(bad[:5])}")
    if all(k is None or len(k) == 0 for k in kp_raw):
        raise InputError(f"{path}: the database holds no keypoints; run feature extraction first")
    missing = [names[k] for k in range(n) if kp_raw[k] is None]
    if missing:
        log.warning("%s: %d image(s) have no keypoints: %s", path, len(missing), ", ".join(missing[:5]))
    kp_raw = [np.zeros((0, 2)) if k is None else k for k in kp_raw]
    matches = _read_pairs(con, "SELECT pair_id, rows, cols, data FROM matches", index, kp_raw, path, "matches")
    tvgs = _read_tvgs(con, index, kp_raw, path)
    return cams, ids, names, cam_of, kp_raw, matches, tvgs


def _check_pair(pid, rows, cols, data, index, kp, path, what):
    pid = int(pid)
    id1, id2 = pid // MAX_IMAGE_ID, pid % MAX_IMAGE_ID
    if id1 not in index or id2 not in index:
        raise InputError(f"{path}: {what} for image ids ({id1}, {id2}), not both in the images table")
    if id1 == id2:
        raise InputError(f"{path}: {what} pair id {pid} pairs image {id1} with itself")
    if cols != 2:
        raise InputError(f"{path}: {what} of pair ({id1}, {id2}) have {cols} columns, expected 2")
    m = _blob(data, np.uint32, rows, cols, f"{what} of pair ({id1}, {id2})", path).astype(np.int64)
    a, b = index[id1], index[id2]
    if len(m) and (m[:, 0].max() >= len(kp[a]) or m[:, 1].max() >= len(kp[b])):
        raise InputError(f"{path}: {what} of pair ({id1}, {id2}) index keypoints that do not exist")
    return a, b, m


def _read_pairs(con, sql, index, kp, path, what) -> dict:
    out = {}
    for pid, rows, cols, data in con.execute(sql):
        if not rows:
            continue
        a, b, m = _check_pair(pid, rows, cols, data, index, kp, path, what)
        out[(a, b) if a < b else (b, a)] = m if a < b else m[:, ::-1].copy()
    return out


def _read_tvgs(con, index, kp, path) -> dict:
    """(a, b) -> (inliers, F_colmap, E_colmap, config), oriented so a < b in Linea's order."""
    out = {}
    for pid, rows, cols, data, config, F, E in con.execute(
            "SELECT pair_id, rows, cols, data, config, F, E FROM two_view_geometries"):
        if not rows or int(config) not in _USABLE_CONFIGS:
            continue
        a, b, m = _check_pair(pid, rows, cols, data, index, kp, path, "two-view inliers")
        Fc, Ec = _mat3(F), _mat3(E)
        if a > b:  # Linea's name order reverses COLMAP's id order: transpose the pair
            a, b, m = b, a, m[:, ::-1].copy()
            Fc = None if Fc is None else Fc.T.copy()
            Ec = None if Ec is None else Ec.T.copy()
        out[(a, b)] = (m, Fc, Ec, int(config))
    return out


# ---------------------------------------------------------------------------
# Linea's own feature cache: images 1..n in ImageSet order


def read_cached_features(path: str | Path, n: int):
    """Keypoints (Linea pixels), scale/orientation and uint8 descriptors of images 1..n of a cache database."""
    path = Path(path)
    con = _connect(path)
    try:
        kps, so, desc = [None] * n, [None] * n, [None] * n
        for iid, r, c, data in con.execute("SELECT image_id, rows, cols, data FROM keypoints"):
            if not 1 <= iid <= n:
                raise InputError(f"{path}: cache holds image id {iid} outside 1..{n}")
            k = _blob(data, np.float32, r, c, f"keypoints of image {iid}", path) if r else np.zeros((0, 4), np.float32)
            kps[iid - 1] = k[:, :2].astype(np.float64) - COLMAP_PIXEL_OFFSET
            so[iid - 1] = k[:, 2:4].copy() if c >= 4 else np.zeros((len(k), 2), np.float32)
        for iid, r, c, data in con.execute("SELECT image_id, rows, cols, data FROM descriptors"):
            if 1 <= iid <= n:
                desc[iid - 1] = _blob(data, np.uint8, r, c, f"descriptors of image {iid}", path) if r else np.zeros((0, 128), np.uint8)
    finally:
        con.close()
    if any(k is None for k in kps) or any(d is None or len(d) != len(k) for d, k in zip(desc, kps)):
        raise InputError(f"{path}: incomplete feature cache")
    return kps, so, desc


def read_cached_pairs(path: str | Path, n_keypoints: list[int]) -> tuple[dict, dict]:
    """Matches {(i, j): (m, 2)} and verified geometry {(i, j): (inliers, F, E or None)} of a cache database."""
    path = Path(path)
    con = _connect(path)
    index = {k + 1: k for k in range(len(n_keypoints))}
    fake_kp = [np.zeros((c, 0)) for c in n_keypoints]
    try:
        matches = _read_pairs(con, "SELECT pair_id, rows, cols, data FROM matches", index, fake_kp, path, "matches")
        tvgs = _read_tvgs(con, index, fake_kp, path)
    finally:
        con.close()
    geo = {}
    for key, (m, Fc, Ec, config) in tvgs.items():
        F = None if Fc is None else unit_matrix(F_from_colmap(Fc))
        if F is None:
            continue
        geo[key] = (m, F, None if Ec is None or config != _CALIBRATED else unit_matrix(Ec.T))
    return matches, geo
