"""The peers, run on the very same COLMAP database as Linea: GLOMAP and COLMAP incremental.

Each runs in a child process with a time limit, so that a crash or a hang
of a peer becomes a row marked failed, not the end of the benchmark. The
child times the peer itself (wall time of the mapping call only).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PEERS = ("glomap", "colmap")


@dataclass
class PeerResult:
    """A peer's largest model, in Linea's image order."""

    name: str
    registered: np.ndarray  # (n,) bool
    R: np.ndarray  # (n, 3, 3) camera from world, NaN where not registered
    C: np.ndarray  # (n, 3)
    focal: np.ndarray  # (n,) pixels
    mean_reprojection_error_px: float
    seconds: float
    n_models: int
    error: str | None = None
    n_points: int = 0
    n_observations: int = 0


def _child(peer: str, db: str | None, images: str, names: list[str], queue, seed: int, refine_intrinsics: bool):
    import pycolmap

    pycolmap.logging.minloglevel = 2
    out = tempfile.mkdtemp(prefix=f"linea-{peer}-")
    try:
        t0 = time.perf_counter()
        if db is None:  # end to end: the peer's own features and matches, with its defaults
            db = str(Path(out) / "database.db")
            pycolmap.extract_features(db, images, image_names=names)
            pycolmap.match_exhaustive(db)
        if peer == "glomap":
            opt = pycolmap.GlobalPipelineOptions()
            opt.random_seed = seed
            ba = opt.mapper.bundle_adjustment
            ba.refine_focal_length = ba.refine_extra_params = refine_intrinsics
            recs = pycolmap.global_mapping(db, images, out, opt)
        else:
            opt = pycolmap.IncrementalPipelineOptions()
            opt.random_seed = seed
            opt.ba_refine_focal_length = opt.ba_refine_extra_params = refine_intrinsics
            recs = pycolmap.incremental_mapping(db, images, out, opt)
        seconds = time.perf_counter() - t0
        n = len(names)
        index = {nm: i for i, nm in enumerate(names)}
        reg = np.zeros(n, bool)
        R = np.full((n, 3, 3), np.nan)
        C = np.full((n, 3), np.nan)
        f = np.full(n, np.nan)
        err = float("nan")
        n_points = n_obs = 0
        if recs:
            rec = max(recs.values(), key=lambda r: r.num_reg_images())
            for img in rec.images.values():
                if not img.has_pose or img.name not in index:
                    continue
                i = index[img.name]
                pose = img.cam_from_world()
                R[i] = pose.rotation.matrix()
                C[i] = -R[i].T @ np.asarray(pose.translation)
                f[i] = float(np.mean(img.camera.focal_length_x if hasattr(img.camera, "focal_length_x") else img.camera.params[0]))
                reg[i] = True
            rec.update_point_3d_errors()
            err = float(rec.compute_mean_reprojection_error())
            n_points, n_obs = rec.num_points3D(), rec.compute_num_observations()
        queue.put(PeerResult(peer, reg, R, C, f, err, seconds, len(recs), None, n_points, n_obs))
    except Exception as e:  # the peer failed: say so in its row
        queue.put(PeerResult(peer, np.zeros(len(names), bool), np.full((len(names), 3, 3), np.nan),
                             np.full((len(names), 3), np.nan), np.full(len(names), np.nan), float("nan"),
                             float("nan"), 0, f"{type(e).__name__}: {e}"))


def run_peer(peer: str, database: Path | None, images: Path | None, names: list[str], timeout_s: float = 600.0,
             seed: int = 0, refine_intrinsics: bool = True) -> PeerResult:
    """Run GLOMAP (`glomap`) or COLMAP incremental (`colmap`) on `database`.

    `refine_intrinsics=False` holds the database's cameras fixed in the peer's bundle adjustment, as Linea
    holds a calibration file's: comparisons on calibrated input then treat intrinsics alike.

    `images` may be an empty folder for synthetic scenes: the peers only read
    pixels for point colours. Without a database the peer runs end to end on
    the images `names` in `images`: its own features and exhaustive matching.
    """
    if peer not in PEERS:
        raise ValueError(f"unknown peer {peer!r}")
    if images is None:
        images = Path(tempfile.mkdtemp(prefix="linea-noimages-"))
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(peer, None if database is None else str(database), str(images),
                                               list(names), q, seed, refine_intrinsics))
    p.start()
    res, deadline = None, time.monotonic() + timeout_s
    while res is None and time.monotonic() < deadline:
        try:
            res = q.get(timeout=1.0)
        except queue.Empty:
            if not p.is_alive():  # died (a crash) without a result: no point in waiting on
                try:
                    res = q.get(timeout=1.0)
                except queue.Empty:
                    break
    p.join(5)
    if p.is_alive():
        p.terminate()
        p.join()
    if res is None:
        n = len(names)
        reason = f"no result within {timeout_s:.0f} s" if p.exitcode in (None, 0, -15) else f"crashed (exit code {p.exitcode})"
        res = PeerResult(peer, np.zeros(n, bool), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan),
                         np.full(n, np.nan), float("nan"), float("nan"), 0, reason)
    return res
