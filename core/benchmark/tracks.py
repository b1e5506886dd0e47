"""`linea benchmark tracks`: the uncalibrated track collections of the paper (Tables 7 and 12).

For each `.mat` file: Linea VC, R4 (when `auto` finds the collection fully
collinear) and GPSFM, the mean reprojection error after bundle adjustment and
the time, beside the paper's values for the same dataset. The reprojection
error is that of the projective BA (the paper's measure) over every
observation of the registered images, as EVALUATION.md counts it; the error
over the inliers the cleaning kept stands beside it, with how many
observations and points were removed. The error after the metric upgrade
and Euclidean BA is reported too, over all observations.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..parallel import thread_count
from ..pipeline import PipelineOptions, load_input
from ..solver import choose_method
from .common import markdown_table, median, plot, with_method, write_json

# Table 12: (error of the paper's VC, error of GPSFM [14]) in pixels, and their times in seconds.
PAPER_TABLE_12 = {
    "Dino 319": (0.43, 0.43, 12.32, 3.64), "Dino 4983": (0.43, 0.42, 15.75, 4.65), "Corridor": (0.26, 0.26, 2.48, 1.03),
    "House": (0.34, 0.34, 1.82, 0.94), "Gustav Vasa": (0.16, 0.16, 4.90, 2.47), "Folke Filbyter": (0.26, 0.82, 14.30, 6.70),
    "Park Gate": (0.31, 0.31, 19.68, 9.25), "Nijo": (0.39, 0.39, 7.02, 3.80), "Drinking Fountain": (0.28, 0.28, 4.64, 2.12),
    "Golden Statue": (0.22, 0.22, 10.08, 5.05), "Jonas Ahls": (0.18, 0.18, 13.84, 5.49), "De Guerre": (0.26, 0.26, 34.32, 11.19),
    "Sphinx": (0.34, 0.34, 39.63, 31.41),
}


COLUMNS = [("dataset", "dataset", 0), ("method", "method", 0), ("images", "images", 0), ("points", "points", 0),
           ("registered_fraction", "registered", 2),
           ("reprojection_px_projective", "reproj. after proj. BA, all obs. (px)", 3), ("paper_px", "paper (px)", 2),
           ("reprojection_px_projective_inliers", "proj. BA, inliers (px)", 3),
           ("reprojection_px", "after metric BA, all obs. (px)", 3),
           ("observations_removed", "obs. removed (final)", 0), ("points_removed", "points removed (final)", 0),
           ("seconds", "time (s)", 2), ("paper_s", "paper time (s)", 2), ("repeats", "repeats", 0)]


def run_file(path: Path, method: str, repeats: int, threads: int = 1) -> dict:
    from .. import pipeline

    options = with_method(PipelineOptions(), method)
    options = replace(options, frontend=replace(options.frontend, threads=threads))
    times, row = [], {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            r = pipeline.run(path, options)
        except Exception as e:
            return {"error": f"{type(e).__name__}: {e}"}
        times.append(time.perf_counter() - t0)
        n = r.inputs.graph.n_images
        best = r.models[0]
        projective = best.info.get("projective_ba", {})
        everything = r.reprojection([best])
        row = {"images": n, "points": int(r.inputs.tracks.n_tracks), "registered_fraction": best.n_registered / n,
               "reprojection_px_projective": projective.get("mean_error_all_observations_px", np.nan),
               "reprojection_px_projective_inliers": projective.get("mean_error_inliers_px", np.nan),
               "reprojection_px": everything["mean_px"], "reprojection_px_inliers": best.mean_reprojection_error(),
               "observations": everything["observations"], "observations_removed": everything["observations_removed"],
               "points_removed": everything["points_removed"],
               "reprojection_px_before_ba": r.models_before_ba[0].mean_reprojection_error(),
               "virtual_cameras": 0 if r.averaged.virtual is None else int(r.averaged.virtual.n),
               "triplets": int(r.cover.kept.sum())}
    row["seconds"] = median(times)
    row["repeats"] = repeats
    return row


def add_parser(sub):
    p = sub.add_parser("tracks", help="the paper's uncalibrated track files: VC, R4, GPSFM against Table 12")
    p.add_argument("paths", nargs="+", help="folders of .mat files, or .mat files")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="benchmark-tracks")
    p.add_argument("--threads", type=int, default=0, help="threads for the averaging's batches (default: all cores, "
                   "as linea reconstruct)")
    p.set_defaults(func=main)


def main(a) -> int:
    files = []
    for p in map(Path, a.paths):
        files += sorted(p.glob("*.mat")) if p.is_dir() else [p]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    threads = thread_count(a.threads)
    print(f"threads: {threads}", flush=True)
    for f in files:
        name = f.stem
        inputs = load_input(f, PipelineOptions())
        auto, _ = choose_method(inputs.graph)
        methods = ["vc", "gpsfm"] + (["r4"] if auto == "r4" else [])
        paper = PAPER_TABLE_12.get(name)
        for m in methods:
            r = run_file(f, m, a.repeats, threads)
            label = {"vc": "Linea VC", "r4": "Linea R4", "gpsfm": "Linea GPSFM"}[m]
            r.update({"dataset": name, "threads": threads, "method": label})
            if paper:
                r["paper_px"] = paper[0] if m in ("vc", "r4") else paper[1]
                r["paper_s"] = paper[2] if m in ("vc", "r4") else paper[3]
            rows.append(r)
            print(f"{name} {m}: {r.get('reprojection_px_projective', r.get('error'))}", flush=True)
    print()
    print(markdown_table(rows, COLUMNS))
    write_json(out / "results.json", rows)
    names = sorted({r["dataset"] for r in rows})
    series = {}
    for label in ("Linea VC", "Linea GPSFM"):
        series[label] = (list(range(len(names))), [next((r.get("reprojection_px_projective", np.nan) for r in rows
                                                         if r["dataset"] == n and r["method"] == label), np.nan) for n in names])
    series["paper (VC)"] = (list(range(len(names))), [PAPER_TABLE_12.get(n, (np.nan,))[0] for n in names])
    plot(out / "tracks_error.png", series, "dataset (" + ", ".join(names) + ")", "reprojection error (px)",
         "Track files: error after projective BA")
    print(f"\nresults: {out / 'results.json'}")
    return 0
