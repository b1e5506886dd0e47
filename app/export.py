"""Export a result: a COLMAP model, a PLY point cloud, or the whole `linea reconstruct` output folder.

Thin wrappers over core's writers, with the checks a GUI needs: an export
never deletes or overwrites a user's files. A COLMAP model goes into a new
or empty folder; a PLY file is replaced only after the save dialog asked.
(PNGs of the views are Qt work and live in the main window.)
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from core.errors import InputError
from core.pipeline import write_outputs


def _empty_or_new(folder: Path) -> None:
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise InputError(f"{folder}: choose a new or empty folder for the export (it is not empty)")


def export_colmap(result, folder: str | Path) -> list[Path]:
    """COLMAP binary model(s) (cameras.bin, images.bin, points3D.bin...) in `folder` (new or empty)."""
    from core.io.output import write_sparse_models

    folder = Path(folder)
    _empty_or_new(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    try:
        written = write_sparse_models(tmp / "model", result.models)
        if not written:
            raise InputError("no metric model to export as COLMAP (projective models need the metric upgrade)")
        if folder.exists():
            folder.rmdir()  # empty, checked above
        (tmp / "model").rename(folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return [folder / p.relative_to(tmp / "model") for p in written]


def export_ply(result, path: str | Path) -> int:
    """The points of every model, coloured, as a binary PLY; returns the number of points written."""
    from core.io.output import write_points

    path = Path(path)
    if path.suffix.lower() != ".ply":
        path = path.with_suffix(".ply")
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_points(path, result.models)


def export_all(result, folder: str | Path, cache: str | Path | None = None) -> Path:
    """The full output of `linea reconstruct` (report.json, cameras.json, points.ply, sparse/)."""
    folder = Path(folder)
    _empty_or_new(folder)
    if folder.exists():
        folder.rmdir()
    return write_outputs(result, folder, overwrite=False, cache=cache)
