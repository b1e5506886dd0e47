"""Metric Models as COLMAP reconstructions: for bundle adjustment with pycolmap, and for export.

One PINHOLE camera per registered image (or one shared camera, when the
focal length is refined jointly), a trivial rig and frame each, the
observations of every track as the image's points2D, and the points with
their colours. A model with a radial lens term (`info["radial"]`, one k per
image, from a bundle adjustment that refined it) has SIMPLE_RADIAL cameras:
its tracks hold undistorted pixels, so that every other stage stays
pinhole, and its points2D are the observations distorted again.
`write_sparse` writes COLMAP binary (cameras.bin, images.bin, points3D.bin,
plus rigs.bin and frames.bin, which COLMAP 3.8 ignores).

Point and camera ids: image i is id i+1, track t is point3D id t+1, so a
refined reconstruction maps straight back onto the Model.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..geometry import projection_from_pose, through_lens
from ..model import Model
from .calibration import COLMAP_PIXEL_OFFSET

log = logging.getLogger(__name__)


def _check_metric(model: Model) -> None:
    if not model.metric or model.K is None or model.R is None or model.C is None:
        raise ValueError("COLMAP export needs a metric model (K, R, C); upgrade a projective model first")


def to_pycolmap(model: Model, shared_camera: bool = False):
    """pycolmap.Reconstruction of a metric Model (registered images, finite points seen twice or more)."""
    import pycolmap

    _check_metric(model)
    reg = np.flatnonzero(model.registered)
    K = model.K
    skew = np.abs(K[reg, 0, 1]) > 1e-6 * K[reg, 0, 0]
    if np.any(skew):
        log.warning("%d camera(s) have skew, which COLMAP's PINHOLE model drops", int(skew.sum()))
    if shared_camera and not np.allclose(K[reg], K[reg[0]], rtol=1e-6, atol=1e-6):
        raise ValueError("shared_camera needs equal intrinsics on every registered image")

    radial = model.info.get("radial")
    rec = pycolmap.Reconstruction()
    cam_of = {}
    for i in reg:
        cid = 1 if shared_camera else int(i) + 1
        cam_of[int(i)] = cid
        if shared_camera and cid in rec.cameras:
            continue
        w, h = (int(round(v)) for v in model.sizes[i])
        c = [K[i, 0, 2] + COLMAP_PIXEL_OFFSET, K[i, 1, 2] + COLMAP_PIXEL_OFFSET]
        if radial is None:
            cam = pycolmap.Camera(camera_id=cid, model="PINHOLE", width=w, height=h, params=[K[i, 0, 0], K[i, 1, 1], *c])
        else:
            cam = pycolmap.Camera(camera_id=cid, model="SIMPLE_RADIAL", width=w, height=h,
                                  params=[0.5 * (K[i, 0, 0] + K[i, 1, 1]), *c, radial[i]])
        rec.add_camera_with_trivial_rig(cam)

    # observations of registered images, of finite points, in tracks still seen twice
    t = model.tracks
    finite = np.all(np.isfinite(model.points), axis=1) if len(model.points) else np.zeros(0, bool)
    obs = np.flatnonzero(model.registered[t.image] & finite[t.track]) if len(t.track) else np.zeros(0, int)
    count = np.bincount(t.track[obs], minlength=t.n_tracks)
    obs = obs[count[t.track[obs]] >= 2]
    order = np.lexsort((obs, t.image[obs]))  # by image, then observation order
    obs = obs[order]
    img = t.image[obs]
    starts = np.searchsorted(img, reg)
    ends = np.searchsorted(img, reg, side="right")
    p2d_idx = np.empty(len(obs), dtype=np.int64)
    for k, i in enumerate(reg):
        p2d_idx[starts[k]:ends[k]] = np.arange(ends[k] - starts[k])
        xy = t.xy[obs[starts[k]:ends[k]]]
        if radial is not None:  # the observations as the lens saw them
            xy = through_lens(xy, K[i], radial[i], distort=True)
        xy = xy + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(name=model.names[i], keypoints=np.ascontiguousarray(xy, np.float64),
                               camera_id=cam_of[int(i)], image_id=int(i) + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(model.R[i]), -model.R[i] @ model.C[i])
        rec.add_image_with_trivial_frame(image, pose)

    # points: observations grouped by track
    tr = t.track[obs]
    by_track = np.argsort(tr, kind="stable")
    tr_sorted = tr[by_track]
    bounds = np.flatnonzero(np.diff(np.concatenate([[-1], tr_sorted, [t.n_tracks + 1]])))
    image_ids = (t.image[obs] + 1)[by_track].tolist()
    p2d = p2d_idx[by_track].tolist()
    colors = model.colors if model.colors is not None else np.full((t.n_tracks, 3), 128, np.uint8)
    for a, b in zip(bounds[:-1], bounds[1:]):
        track_id = int(tr_sorted[a])
        track = pycolmap.Track()
        for k in range(a, b):
            track.add_element(image_ids[k], p2d[k])
        p = pycolmap.Point3D()
        p.xyz = model.points[track_id]
        p.color = np.asarray(colors[track_id], np.uint8)
        p.track = track
        rec.add_point3D_with_id(track_id + 1, p)
    rec.update_point_3d_errors()  # each point's mean reprojection error, which COLMAP's tools show; else 0
    return rec


def from_pycolmap(rec, model: Model) -> Model:
    """`model` with K, R, C, P and points taken from a reconstruction made by `to_pycolmap`.

    A SIMPLE_RADIAL camera also gives each of its images its k, and the
    image's observations are undistorted again with the refined lens.
    """
    K, R, C = model.K.copy(), model.R.copy(), model.C.copy()
    old_radial = model.info.get("radial")
    radial = None if old_radial is None else np.array(old_radial, float)
    xy = model.tracks.xy
    for iid, image in rec.images.items():
        i = iid - 1
        cam = rec.cameras[image.camera_id]
        K_old = K[i].copy()
        K[i] = cam.calibration_matrix()
        K[i, :2, 2] -= COLMAP_PIXEL_OFFSET
        if cam.model.name == "SIMPLE_RADIAL":
            if radial is None:
                radial = np.zeros(model.n_images)
            seen = model.tracks.image == i
            if xy is model.tracks.xy:
                xy = xy.copy()
            k_old = 0.0 if old_radial is None else float(old_radial[i])
            xy[seen] = through_lens(through_lens(xy[seen], K_old, k_old, distort=True), K[i], float(cam.params[3]), distort=False)
            radial[i] = float(cam.params[3])
        T = image.cam_from_world()
        R[i] = T.rotation.matrix()
        C[i] = -R[i].T @ np.asarray(T.translation, float)
    points = model.points.copy()
    for pid, p in rec.points3D.items():
        points[pid - 1] = p.xyz
    P = model.P.copy()
    reg = model.registered
    P[reg] = projection_from_pose(K[reg], R[reg], C[reg])
    info = dict(model.info) if radial is None else dict(model.info, radial=radial)
    tracks = model.tracks if xy is model.tracks.xy else replace(model.tracks, xy=xy)
    return replace(model, K=K, R=R, C=C, P=P, points=points, tracks=tracks, info=info)


def write_sparse(model: Model, folder: str | Path, shared_camera: bool = False) -> Path:
    """COLMAP binary model of `model` in `folder` (created), readable by pycolmap.Reconstruction(folder)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rec = to_pycolmap(model, shared_camera=shared_camera)
    rec.write_binary(str(folder))
    return folder
