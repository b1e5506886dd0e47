"""The front-end stage: image folder -> verified ViewGraph (features, pairing, matching, two-view RANSAC).

Per-image and per-pair work are pure functions run by `core.parallel.parallel_map`
in a process pool of `threads` workers. Progress and cancellation are checked
between items.

Cache: a COLMAP database (plus a small `.linea.json` beside it and the
keypoint colours in `.colors.npz`). When the images (name, size, mtime) and
feature options match, features are loaded instead of extracted; when the
pair options (matching, RANSAC, K) match too, every pair already tried is
reused, so a rerun with other averaging options, or a longer overlap,
recomputes nothing or only the new pairs. The database is a normal COLMAP
database, so peers can run on it. The cache path is Linea's own: a file there
without a matching `.linea.json` is replaced.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..parallel import CancelFlag, parallel_map
from ..progress import Progress, for_stage
from ..viewgraph import ViewGraph
from .features import FeatureOptions, Features, extract_features
from .matching import MatchOptions, match_descriptors
from .pairing import PAIRINGS, make_pairs
from .twoview import estimate_pair

log = logging.getLogger(__name__)

CACHE_VERSION = 1


@dataclass(frozen=True)
class FrontendOptions:
    """Front-end settings. `threads` changes speed only, so caches ignore it."""

    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    pairing: str = "sequential"
    overlap: int = 10
    threshold_px: float = 1.0  # RANSAC inlier threshold in full-resolution pixels
    confidence: float = 0.9999
    min_inliers: int = 15  # fewest verified matches that make a pair an edge of the viewing graph
    threads: int = 1

    def __post_init__(self):
        if self.pairing not in PAIRINGS:
            raise ValueError(f"pairing must be one of {', '.join(PAIRINGS)}, not {self.pairing!r}")
        if self.overlap < 1 or self.threads < 1 or self.min_inliers < 8 or self.threshold_px <= 0:
            raise ValueError("need overlap >= 1, threads >= 1, min_inliers >= 8 and threshold_px > 0")


# ---------------------------------------------------------------------------
# per-pair job


def match_pair(di, dj, xi, xj, Ki, Kj, match_options: MatchOptions, threshold_px: float, confidence: float,
               min_inliers: int, seed: int):
    """Putative matches of one pair and, when verified, (F, E or None, inlier mask)."""
    m = match_descriptors(di, dj, match_options)
    if len(m) < min_inliers:
        return m, None
    res = estimate_pair(xi[m[:, 0]], xj[m[:, 1]], Ki, Kj, threshold_px, confidence, seed)
    if res is None or int(res[2].sum()) < min_inliers:
        return m, None
    return m, res


# ---------------------------------------------------------------------------
# cache


def _meta_path(cache: Path) -> Path:
    return cache.with_name(cache.name + ".linea.json")


def _colors_path(cache: Path) -> Path:
    return cache.with_name(cache.name + ".colors.npz")


def _pair_fingerprint(options: FrontendOptions, K: np.ndarray | None) -> dict:
    return {"matching": options.matching.fingerprint(), "threshold_px": options.threshold_px,
            "confidence": options.confidence, "min_inliers": options.min_inliers,
            "K": None if K is None else np.round(np.asarray(K, float), 9).tolist()}


def _load_meta(cache: Path | None) -> dict | None:
    if cache is None or not cache.is_file() or not _meta_path(cache).is_file():
        return None
    try:
        meta = json.loads(_meta_path(cache).read_text())
    except (OSError, ValueError):
        return None
    return meta if meta.get("version") == CACHE_VERSION else None


def _save_meta(cache: Path, meta: dict) -> None:
    tmp = _meta_path(cache).with_suffix(".tmp")
    tmp.write_text(json.dumps(meta))
    os.replace(tmp, _meta_path(cache))


def _load_features(cache: Path, n: int, sizes: np.ndarray) -> list[Features] | None:
    from ..io.colmap_db import read_cached_features

    try:
        kps, so, desc = read_cached_features(cache, n)
        with np.load(_colors_path(cache)) as z:
            colors, offsets = z["colors"], z["offsets"]
    except (InputError, OSError, KeyError, ValueError) as e:
        log.warning("%s: feature cache unusable (%s); extracting again", cache, e)
        return None
    if len(offsets) != n + 1 or any(offsets[k + 1] - offsets[k] != len(kps[k]) for k in range(n)):
        return None
    return [Features(kps[k], so[k], desc[k], colors[offsets[k]:offsets[k + 1]], (int(sizes[k, 0]), int(sizes[k, 1])))
            for k in range(n)]


def _new_cache(cache: Path, image_set, K, feats: list[Features]):
    """A fresh cache database with cameras, images and features; returns the open pycolmap Database."""
    from ..io.colmap_db import open_new_database, write_features

    cache.parent.mkdir(parents=True, exist_ok=True)
    _meta_path(cache).unlink(missing_ok=True)  # invalid until the new meta is written
    db = open_new_database(cache, image_set.names, image_set.sizes, K)
    write_features(db, [f.keypoints for f in feats], [f.descriptors for f in feats], [f.scale_orientation for f in feats])
    offsets = np.concatenate([[0], np.cumsum([len(f.keypoints) for f in feats])])
    np.savez(_colors_path(cache), colors=np.concatenate([f.colors for f in feats]).reshape(-1, 3), offsets=offsets)
    return db


# ---------------------------------------------------------------------------
# the stage


def extract_and_match(image_set, K: np.ndarray | None, options: FrontendOptions = FrontendOptions(),
                      progress: Progress | None = None, cancel: CancelFlag | None = None,
                      cache: str | Path | None = None) -> ViewGraph:
    """Verified two-view geometry of the images of `image_set` (calibrated when K (n, 3, 3) is given).

    `progress(stage, fraction, message)` hears of the "features" stage, then of "matching" (with
    verification), each from 0 to 1.
    """
    import pycolmap

    from ..io.colmap_db import add_legacy_columns, delete_pair, read_cached_pairs, write_pair

    n = len(image_set.names)
    if K is not None:
        K = np.asarray(K, float).reshape(n, 3, 3)
    cache = Path(cache) if cache is not None else None
    meta = _load_meta(cache)
    images_fp = image_set.fingerprint()
    feats_fp = options.features.fingerprint()
    pair_fp = _pair_fingerprint(options, K)
    t0 = time.perf_counter()
    feats = None
    if meta is not None and meta["images"] == images_fp and meta["features"] == feats_fp:
        feats = _load_features(cache, n, image_set.sizes)
    features_cached = feats is not None
    if feats is None:
        args = [(p, options.features) for p in image_set.paths]
        feats = parallel_map(extract_features, args, options.threads, for_stage(progress, "features"), cancel, "features")
    t_features = time.perf_counter() - t0
    if progress is not None:
        progress("features", 1.0, "features loaded from cache" if features_cached else "features done")

    t1 = time.perf_counter()
    pairs = make_pairs(n, options.pairing, options.overlap)
    if progress is not None:  # matching starts now: writing the cache and starting the workers are its work
        progress("matching", 0.0, f"{len(pairs)} pairs to match")
    tried: set = set()
    db = None
    if cache is not None:
        if features_cached and meta["pairs"] == pair_fp:
            tried = {tuple(p) for p in meta["tried"]}
            db = pycolmap.Database.open(str(cache))
        else:
            db = _new_cache(cache, image_set, K, feats)
            meta = {"version": CACHE_VERSION, "images": images_fp, "features": feats_fp, "pairs": pair_fp, "tried": []}
            _save_meta(cache, meta)
    results: dict = {}
    reuse = [tuple(map(int, p)) for p in pairs if tuple(map(int, p)) in tried]
    if reuse:
        matches, geo = read_cached_pairs(cache, [len(f.keypoints) for f in feats])
        for key in reuse:
            m = matches.get(key, np.zeros((0, 2), np.int64))
            g = geo.get(key)
            results[key] = (m, g)
    todo = [tuple(map(int, p)) for p in pairs if tuple(map(int, p)) not in tried]
    scale = np.array([max(1.0, max(f.size) / options.features.max_image_size) for f in feats])
    args = [(feats[i].descriptors, feats[j].descriptors, feats[i].keypoints, feats[j].keypoints,
             None if K is None else K[i], None if K is None else K[j], options.matching,
             options.threshold_px * max(scale[i], scale[j]), options.confidence, options.min_inliers, i * 100003 + j)
            for i, j in todo]
    buffer: list = []

    def flush():
        if db is None or not buffer:
            return
        with pycolmap.DatabaseTransaction(db):
            for (i, j), (m, res) in buffer:
                delete_pair(db, i, j)
                if res is None:
                    write_pair(db, i, j, m, None, None)
                else:
                    F, E, mask = res
                    xi_n = xj_n = None
                    if E is not None:
                        xi_n = _norm(feats[i].keypoints[m[mask, 0]], K[i])
                        xj_n = _norm(feats[j].keypoints[m[mask, 1]], K[j])
                    write_pair(db, i, j, m, m[mask], F, E, xi_n, xj_n)
        meta["tried"].extend([list(k) for k, _ in buffer])
        _save_meta(cache, meta)
        buffer.clear()

    def on_result(k, res):
        m, r = res
        key = todo[k]
        results[key] = (m, None if r is None else (m[r[2]], r[0], r[1]))
        buffer.append((key, res))
        if len(buffer) >= 32:
            flush()

    try:
        parallel_map(match_pair, args, options.threads, for_stage(progress, "matching"), cancel, "matching", on_result)
    finally:
        try:
            flush()
        finally:
            if db is not None:
                db.close()
                add_legacy_columns(cache)
    t_matching = time.perf_counter() - t1
    if progress is not None:
        progress("matching", 1.0, f"{len(pairs)} pairs matched")
    return _graph(image_set, K, feats, pairs, results, options, t_features, t_matching, features_cached, len(reuse))


def _norm(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (x - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])


def _graph(image_set, K, feats, pairs, results, options, t_features, t_matching, features_cached, n_reused) -> ViewGraph:
    kept, inliers, Fs, Es, putative = [], [], [], [], []
    for i, j in pairs:
        m, g = results[(int(i), int(j))]
        if g is None or len(g[0]) < options.min_inliers:
            continue
        kept.append((i, j))
        inliers.append(np.asarray(g[0], dtype=np.int64))
        Fs.append(g[1])
        Es.append(g[2])
        putative.append(np.asarray(m, dtype=np.int64))
    calibrated = K is not None
    return ViewGraph(
        names=list(image_set.names),
        sizes=np.asarray(image_set.sizes, float),
        keypoints=[f.keypoints for f in feats],
        pairs=np.array(kept, dtype=int).reshape(-1, 2),
        inliers=inliers,
        F=np.array(Fs).reshape(-1, 3, 3),
        K=K,
        E=np.array(Es).reshape(-1, 3, 3) if calibrated else None,
        putative=putative,
        colors=[f.colors for f in feats],
        info={"source": "images", "folder": str(image_set.folder), "n_pairs_tried": len(pairs),
              "timings_s": {"features": t_features, "matching": t_matching},
              "features_cached": features_cached, "pairs_cached": n_reused,
              "options": asdict(options)},
    )
