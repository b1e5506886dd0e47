"""Benchmark: SIFT extractors on real KITTI frames, speed and match quality against ground truth.

    PYTHONPATH=. python tests/frontend/bench_features.py [--frames 10] [--overlap 10]

For each extractor setting: extraction time per image, matching time per
pair, verified inliers per pair (calibrated RANSAC, 1 px), the share of
those inliers within 3 px of the true epipolar line (from poses.txt), the
relative rotation error and the translation direction error of each pair,
and the tracks that union-find builds. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from core.frontend.features import FeatureOptions, extract_features
from core.frontend.matching import MatchOptions
from core.frontend.pairing import sequential_pairs
from core.frontend.run import match_pair
from core.geometry import project_to_so3, rotation_angle_deg, skew
from core.tracks import build_tracks
from core.viewgraph import ViewGraph
from core.io.calibration import read_calibration
from core.io.images import list_images

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti06_frames000-050"
SETTINGS = {
    "opencv (default contrast)": FeatureOptions(backend="opencv"),
    "opencv (COLMAP's threshold)": FeatureOptions(backend="opencv", peak_threshold=0.02 / 3),
    "pycolmap (default)": FeatureOptions(backend="pycolmap"),
}


def ground_truth(n):
    poses = np.loadtxt(DATA / "poses.txt").reshape(-1, 3, 4)[:n]
    Rwc = project_to_so3(poses[:, :, :3])
    return np.swapaxes(Rwc, -1, -2), poses[:, :, 3]  # camera from world, centres


def run(name, fo, paths, K, pairs, R, C):
    t = time.perf_counter()
    feats = [extract_features(p, fo) for p in paths]
    t_feat = (time.perf_counter() - t) / len(paths)
    t = time.perf_counter()
    res = [match_pair(feats[i].descriptors, feats[j].descriptors, feats[i].keypoints, feats[j].keypoints,
                      K[i], K[j], MatchOptions(), 1.0, 0.9999, 15, int(i * 1000 + j)) for i, j in pairs]
    t_match = (time.perf_counter() - t) / len(pairs)
    n_in, prec, rot, trans, kept, inl, Fs, Es = [], [], [], [], [], [], [], []
    Kinv = np.linalg.inv(K[0])
    for (i, j), (m, r) in zip(pairs, res):
        if r is None:
            continue
        F, E, mask = r
        mi = m[mask]
        xi, xj = feats[i].keypoints[mi[:, 0]], feats[j].keypoints[mi[:, 1]]
        Eg = R[i] @ skew(C[i] - C[j]) @ R[j].T
        Fg = Kinv.T @ Eg @ Kinv
        l = np.c_[xj, np.ones(len(xj))] @ Fg.T
        d = np.abs(np.sum(np.c_[xi, np.ones(len(xi))] * l, axis=1)) / np.hypot(l[:, 0], l[:, 1])
        prec.append(np.mean(d < 3.0))  # KITTI's GPS/INS poses are themselves off by ~0.1 degree between frames
        ni, nj = (xi - K[i][:2, 2]) / K[i][0, 0], (xj - K[j][:2, 2]) / K[j][0, 0]
        _, Rij, tij, _ = cv2.recoverPose(E, nj, ni, np.eye(3))  # x_i = Rij x_j + tij
        rot.append(float(rotation_angle_deg(Rij.T @ (R[i] @ R[j].T))))
        tg = R[i] @ (C[j] - C[i])  # x_i = R_i R_j^T x_j + R_i (C_j - C_i)
        tg /= np.linalg.norm(tg)
        trans.append(float(np.degrees(np.arccos(np.clip(abs(tij.ravel() @ tg), -1, 1)))))
        n_in.append(len(mi))
        kept.append((i, j))
        inl.append(mi)
        Fs.append(F)
        Es.append(E)
    g = ViewGraph([str(p) for p in paths], np.zeros((len(paths), 2)), [f.keypoints for f in feats],
                  np.array(kept).reshape(-1, 2), inl, np.array(Fs))
    tr = build_tracks(g)
    return {
        "setting": name, "keypoints/img": np.mean([len(f.keypoints) for f in feats]),
        "extract s/img": t_feat, "match+RANSAC s/pair": t_match, "verified pairs": f"{len(kept)}/{len(pairs)}",
        "inliers/pair (median)": np.median(n_in), "inliers <3px of GT epipolar": np.mean(prec),
        "rot err deg (median)": np.median(rot), "trans dir err deg (median)": np.median(trans),
        "tracks": tr.n_tracks, "mean track length": float(np.mean(tr.lengths)) if tr.n_tracks else 0.0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--overlap", type=int, default=10)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    s = list_images(DATA / "image_l")
    paths = list(s.paths[: a.frames])
    K = read_calibration(DATA / "calib.txt", len(paths), s.sizes[: a.frames])
    R, C = ground_truth(len(paths))
    pairs = sequential_pairs(len(paths), a.overlap)
    rows = [run(k, v, paths, K, pairs, R, C) for k, v in SETTINGS.items()]
    keys = list(rows[0])
    print(f"KITTI 06 frames 0-{a.frames - 1}, {len(pairs)} sequential pairs (overlap {a.overlap}), 1 thread")
    for k in keys:
        print(f"{k:28s}" + "".join(f"{_fmt(r[k]):>30s}" for r in rows))


def _fmt(v):
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"


if __name__ == "__main__":
    main()
