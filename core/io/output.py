"""The output folder of `linea reconstruct`, written all at once or not at all.

`atomic_output_dir` builds everything in a hidden temporary folder beside
the target and renames it into place only when every file is written; any
exception, Ctrl-C included, removes the temporary folder and leaves an
existing output untouched. The writers follow EVALUATION.md: report.json,
cameras.json, points.ply and sparse/ (COLMAP binary; sparse/0, sparse/1...
when there are several models).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..errors import InputError
from ..model import Model

log = logging.getLogger(__name__)

REPORT_KEYS = ("method", "calibrated", "n_images", "n_registered", "mean_reprojection_error_px",
               "mean_reprojection_error_px_before_ba", "timings_s", "triplets", "version")
TIMING_KEYS = ("features", "matching", "calibration", "cover", "averaging", "recovery", "bundle_adjustment", "total")
TRIPLET_KEYS = ("total", "collinear", "virtual_cameras")


@contextlib.contextmanager
def atomic_output_dir(target: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that becomes `target` when the block succeeds.

    Raises InputError when `target` exists and `overwrite` is False, or when
    its parent cannot be written.
    """
    target = Path(target).absolute()
    if target.exists() and not target.is_dir():
        raise InputError(f"{target}: exists and is not a folder")
    if target.exists() and not overwrite:
        raise InputError(f"{target}: output folder exists; choose another --out or allow overwriting")
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    except OSError as e:
        raise InputError(f"{parent}: cannot create the output folder here ({e.strerror or e})") from None
    try:
        yield tmp
        _move_into_place(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _move_into_place(tmp: Path, target: Path) -> None:
    """Rename tmp to target; an existing target is set aside first and restored if the rename fails."""
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
        old.rmdir()
        os.replace(target, old)
    try:
        os.replace(tmp, target)
    except BaseException:
        if old is not None:
            os.replace(old, target)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------
# JSON


def _plain(x):
    """JSON-safe copy: numpy to Python, NaN/Inf to null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, Path):
        return str(x)
    return x


def _dump(path: Path, data) -> None:
    path.write_text(json.dumps(_plain(data), indent=2, allow_nan=False) + "\n")


def build_report(method: str, calibrated: bool, n_images: int, n_registered: int,
                 mean_reprojection_error_px: float, mean_reprojection_error_px_before_ba: float,
                 timings_s: dict, triplets: dict, version: str | None = None, **extra) -> dict:
    """A report.json dict with every key EVALUATION.md requires (missing stage timings are 0)."""
    if version is None:
        from .. import __version__ as version
    t = {k: float(timings_s.get(k, 0.0)) for k in TIMING_KEYS}
    if "total" not in timings_s:
        t["total"] = sum(t[k] for k in TIMING_KEYS if k != "total")
    t.update({k: float(v) for k, v in timings_s.items() if k not in t})
    tri = {k: int(triplets.get(k, 0)) for k in TRIPLET_KEYS}
    tri.update({k: v for k, v in triplets.items() if k not in tri})
    report = {"method": method, "calibrated": bool(calibrated), "n_images": int(n_images), "n_registered": int(n_registered),
              "mean_reprojection_error_px": mean_reprojection_error_px,
              "mean_reprojection_error_px_before_ba": mean_reprojection_error_px_before_ba,
              "timings_s": t, "triplets": tri, "version": version}
    report.update(extra)
    return report


def reprojection_summary(report: dict) -> str:
    """The report's reprojection errors in words: over all observations, then over the inliers BA kept."""
    r = report["reprojection"]
    return (f"reprojection error {report['mean_reprojection_error_px']:.3f} px over all "
            f"{r['all_observations']['observations']} observations (median {r['all_observations']['median_px']:.3f}; "
            f"{report['mean_reprojection_error_px_before_ba']:.3f} before BA), "
            f"{r['inliers']['mean_px']:.3f} px over the {r['inliers']['observations']} kept "
            f"({r['inliers']['mean_px_before_ba']:.3f} before BA)")


def write_report(path: str | Path, report: dict) -> None:
    """report.json; refuses a dict that lacks a key of the contract."""
    missing = [k for k in REPORT_KEYS if k not in report]
    missing += [f"timings_s.{k}" for k in TIMING_KEYS if k not in report.get("timings_s", {})]
    missing += [f"triplets.{k}" for k in TRIPLET_KEYS if k not in report.get("triplets", {})]
    if missing:
        raise ValueError(f"report lacks {', '.join(missing)}")
    _dump(Path(path), report)


def camera_entries(models: Sequence[Model], before: Sequence[Model] | None, calibrated: bool) -> list[dict]:
    """One entry per registered image of each model: name, P, P_before_ba (and R, center, center_before_ba, K, and
    radial_k where bundle adjustment refined the lens)."""
    before = models if before is None else before
    if len(before) != len(models):
        raise ValueError("need one before-BA model per model")
    out = []
    for k, (m, b) in enumerate(zip(models, before)):
        for i in np.flatnonzero(m.registered):
            e = {"name": m.names[i], "P": m.P[i], "P_before_ba": b.P[i]}
            if calibrated and m.R is not None and m.C is not None:
                e["R"] = m.R[i]
                e["center"] = m.C[i]
                e["center_before_ba"] = b.C[i] if b.C is not None else m.C[i]
            if m.metric and m.K is not None:
                e["K"] = m.K[i]
                if m.info.get("radial") is not None:  # COLMAP's SIMPLE_RADIAL: x_d = x (1 + k |x|^2), normalised
                    e["radial_k"] = float(m.info["radial"][i])
            if len(models) > 1:
                e["model"] = k
            out.append(e)
    return out


def write_cameras_json(path: str | Path, models: Sequence[Model], before: Sequence[Model] | None = None,
                       calibrated: bool = True) -> None:
    """cameras.json: a list with one entry per registered image (see `camera_entries`)."""
    _dump(Path(path), camera_entries(models, before, calibrated))


def write_points(path: str | Path, models: Sequence[Model]) -> int:
    """points.ply of all models' finite points, coloured; returns the number written."""
    from .ply import write_ply

    pts = [m.points for m in models if len(m.points)]
    cols = [m.colors if m.colors is not None else np.full((len(m.points), 3), 128, np.uint8) for m in models if len(m.points)]
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    C = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    write_ply(path, P, C)
    return int(np.count_nonzero(np.all(np.isfinite(P), axis=1)))


def write_sparse_models(folder: str | Path, models: Sequence[Model]) -> list[Path]:
    """COLMAP binary models: `folder` itself for one model, folder/0, folder/1... for several.

    Models that are not metric (projective, no upgrade) are skipped with a warning.
    """
    from .colmap_model import write_sparse

    folder = Path(folder)
    metric = [m for m in models if m.metric and m.K is not None and m.R is not None]
    if len(metric) < len(models):
        log.warning("%d projective model(s) have no metric upgrade and are not written to %s", len(models) - len(metric), folder)
    if len(metric) == 1:
        return [write_sparse(metric[0], folder)]
    folder.mkdir(parents=True, exist_ok=True)
    return [write_sparse(m, folder / str(k)) for k, m in enumerate(metric)]


def write_results(out: str | Path, models: Sequence[Model], report: dict, before: Sequence[Model] | None = None,
                  overwrite: bool = False) -> Path:
    """The whole output folder (report.json, cameras.json, points.ply, sparse/), atomically."""
    models = list(models)
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        write_report(tmp / "report.json", report)
        write_cameras_json(tmp / "cameras.json", models, before, bool(report["calibrated"]))
        write_points(tmp / "points.ply", models)
        write_sparse_models(tmp / "sparse", models)
    return Path(out)
