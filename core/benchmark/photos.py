"""`linea benchmark photos`: real photo collections, end to end, against pycolmap's own GLOMAP pipeline.

Each folder runs as a user would run it: `linea reconstruct FOLDER` with the
default options (a calibration file beside the images is used, else EXIF,
else self-calibration), once per SIFT extractor (`--features`), and, beside it, pycolmap's SIFT extraction,
exhaustive matching and global mapping with pycolmap's defaults (which read
EXIF but no calibration file). Both are timed from the image files to the
finished model.

Per method: registered images, points, observations, the mean reprojection
error over every observation its model keeps (so a model that keeps fewer
shows it), the final focal length, the time, and, where the set ships
reference poses (`reference.py`), the mean position error after a
similarity alignment, in the reference's units and as a fraction of its
median camera spacing. The sets default to the three in the shared data
folder: the Sceaux castle (no reference poses), the Middlebury temple ring
and Strecha's Herz-Jesu-P8.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..evaluate import pose_errors
from ..frontend.features import BACKENDS, FeatureOptions
from ..frontend.run import FrontendOptions
from ..io.images import list_images
from ..pipeline import PipelineOptions, run
from .common import markdown_table, write_json
from .peers import run_peer
from .reference import median_spacing, read_reference

SHARED_SETS = ("sceaux_castle/images", "middlebury_temple_ring", "strecha_herzjesu_p8/images")
EXTRACTORS = {"opencv": "OpenCV SIFT", "pycolmap": "COLMAP's SIFT"}


def add_parser(sub):
    p = sub.add_parser("photos", help="photo folders end to end: Linea against pycolmap's GLOMAP pipeline")
    p.add_argument("folders", nargs="*", help="image folders to add to the shared sets")
    p.add_argument("--data", default="../shared/data", help="the shared data folder (its photo sets run too; "
                                                            "'' for none)")
    p.add_argument("--features", nargs="+", default=list(BACKENDS), choices=list(BACKENDS),
                   help="Linea's SIFT extractors, one row each")
    p.add_argument("--no-resection", action="store_true", help="Linea without the resection of left-over images")
    p.add_argument("--no-glomap", action="store_true", help="Linea only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds GLOMAP may take per set")
    p.add_argument("--out", default="benchmark-photos")
    p.set_defaults(func=main)


def photo_sets(data: str, folders: list[str]) -> list[Path]:
    """The shared sets that exist under `data`, then the given folders (each must be a folder)."""
    sets = [Path(data) / s for s in SHARED_SETS if data and (Path(data) / s).is_dir()]
    for f in map(Path, folders):
        if not f.is_dir():
            raise SystemExit(f"linea benchmark photos: {f}: not a folder")
        sets.append(f)
    if not sets:
        raise SystemExit(f"linea benchmark photos: no photo sets (none under {data!r}, and no folder given)")
    return sets


def _errors(R, C, registered, reference) -> dict:
    if reference is None:
        return {}
    R_ref, C_ref, _ = reference
    use = np.asarray(registered, bool) & np.isfinite(C_ref).all(axis=1) & np.isfinite(C).all(axis=1)
    if use.sum() < 3:
        return {}
    e = pose_errors(R, C, use, R_ref, C_ref)
    return {"position_error": e.mean_position, "position_error_spacing": e.mean_position / median_spacing(C_ref),
            "rotation_error_deg": e.mean_rotation}


def linea_row(folder: Path, options: PipelineOptions, reference) -> dict:
    t0 = time.perf_counter()
    try:
        result = run(folder, options)
    except Exception as e:  # the set is not reconstructed: a failed row, not the end of the benchmark
        return {"method": f"Linea, {EXTRACTORS[options.frontend.features.backend]}", "error": f"{type(e).__name__}: {e}",
                "seconds": time.perf_counter() - t0}
    seconds = time.perf_counter() - t0
    m = max(result.models, key=lambda m: m.n_registered)
    obs = m.registered[m.tracks.image]
    row = {"method": f"Linea {result.method.upper()}, {EXTRACTORS[options.frontend.features.backend]}", "seconds": seconds, "registered": m.n_registered,
           "images": m.n_images, "models": len(result.models), "points": len(m.points),
           "observations": int(obs.sum()), "reprojection_px": m.mean_reprojection_error(),
           "calibration": result.inputs.calibration_source}
    if m.K is not None:
        row["focal_px"] = float(np.median(m.K[m.registered, 0, 0]))
    if m.metric:
        row.update(_errors(m.R, m.C, m.registered, reference))
    return row


def glomap_row(folder: Path, names: list[str], seed: int, timeout: float, reference) -> dict:
    res = run_peer("glomap", None, folder, names, timeout_s=timeout, seed=seed)
    row = {"method": "GLOMAP (pycolmap)", "seconds": res.seconds, "registered": int(res.registered.sum()),
           "images": len(names), "models": res.n_models, "points": res.n_points,
           "observations": res.n_observations, "reprojection_px": res.mean_reprojection_error_px,
           "calibration": "pycolmap defaults (EXIF, else a guess), refined"}
    if res.error:
        row["error"] = res.error
    if np.isfinite(res.focal).any():
        row["focal_px"] = float(np.nanmedian(res.focal))
    row.update(_errors(res.R, res.C, res.registered, reference))
    return row


COLUMNS = [("set", "set", 0), ("method", "method", 0), ("registered", "registered", 0), ("images", "of", 0),
           ("points", "points", 0), ("observations", "observations", 0), ("reprojection_px", "reproj. (px)", 3),
           ("focal_px", "focal (px)", 0), ("position_error_spacing", "pos. / spacing", 4),
           ("rotation_error_deg", "rot. (deg)", 3), ("seconds", "time (s)", 1),
           ("error_ratio_vs_glomap", "err / GLOMAP", 2), ("time_ratio_vs_glomap", "time / GLOMAP", 2), ("error", "failed", 0)]


def main(a) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    configurations = [PipelineOptions(frontend=FrontendOptions(features=FeatureOptions(backend=b), threads=a.threads),
                                      resection=not a.no_resection, seed=a.seed) for b in a.features]
    rows, sets = [], photo_sets(a.data, a.folders)
    for folder in sets:
        name = folder.name if folder.name != "images" else folder.parent.name
        names = list_images(folder).names
        reference = read_reference(folder, names)
        found = [linea_row(folder, options, reference) for options in configurations]
        glomap = None if a.no_glomap else glomap_row(folder, names, a.seed, a.timeout, reference)
        for r in found:
            if glomap is not None and glomap.get("position_error") and "position_error" in r:
                r["error_ratio_vs_glomap"] = r["position_error"] / glomap["position_error"]
            if glomap is not None and glomap.get("seconds"):
                r["time_ratio_vs_glomap"] = r["seconds"] / glomap["seconds"]
        found += [glomap] if glomap is not None else []
        for r in found:
            r["set"] = name
            r["reference"] = None if reference is None else reference[2]
            r["resection"] = not a.no_resection
            if "error" in r:
                r["error"] = r["error"][:80]
        rows += found
        print(markdown_table(found, COLUMNS), flush=True)
        write_json(out / "results.json", {"seed": a.seed, "rows": rows})  # a long run cut short keeps what it has
    print(f"\n{markdown_table(rows, COLUMNS)}\n\nresults: {out / 'results.json'}")
    return 0
