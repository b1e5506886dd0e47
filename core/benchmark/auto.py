"""`linea benchmark auto`: what `--method auto` picks on KITTI windows, against VC and R4 on the same graph.

Every window's candidate triplets are collinear, so a triplet test alone
would pick R4 for all of them; some are straight roads, some turn. Each
window is measured once per seed (synthetic points, 0.5 px noise, 10 %
outlier matches, 8 pairs per image) and run through auto, VC and R4 with
the same options. The point is the claim that `auto` never picks a method
that fails where another succeeds. With `--ba --glomap` it also compares the
default with GLOMAP on the same matches (one COLMAP database), after BA.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import replace
from pathlib import Path

from ..frontend.run import FrontendOptions
from ..pipeline import Inputs, PipelineOptions
from .common import linea_on_graph, markdown_table, median, peer_row, write_json

# (sequence, first frame, frames): straight roads of 20 and 300 frames, a 500-frame stretch with a U-turn,
# 30-frame turns whose consecutive triplets turn by under 5 degrees each, and a 300-frame curving road
WINDOWS = ("00:0:20", "06:750:300", "06:250:500", "00:1535:30", "07:125:30", "07:300:300")
METHODS = ("auto", "vc", "r4")
TRUTH_START = "BA from the true cameras"


def window_input(window: str, seed: int, calibrated: bool, threads: int):
    from .. import pipeline
    from ..tracks import build_tracks
    from ..synthetic import MeasureOptions, SceneOptions, make_scene, measure

    seq, start, n = window.split(":")
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=int(n), n_points=60 * int(n), seed=seed,
                                    kitti_sequence=seq, kitti_start=int(start)))
    graph = measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=calibrated, seed=seed,
                                          max_pairs_per_image=8, threads=threads))
    graph = pipeline.screen_baselines(graph)
    return scene, Inputs("synthetic", Path("."), graph, build_tracks(graph), "ground-truth K" if calibrated else "none")


def run(windows, seeds, calibrated: bool, ba: bool, threads: int, glomap: bool = False,
        from_truth: bool = False, linea_methods=METHODS) -> list[dict]:
    from ..io.colmap_db import write_database
    from ..solver import choose_method
    from .common import ba_from_truth
    from .peers import run_peer

    rows = []
    methods = tuple(linea_methods) + (("glomap",) if glomap else ()) + ((TRUTH_START,) if from_truth else ())
    for window in windows:
        for seed in seeds:
            scene, inputs = window_input(window, seed, calibrated, threads)
            pick, why = choose_method(inputs.graph, seed=seed)
            wanted = {m for m in linea_methods if m != "auto"} | ({pick} if "auto" in linea_methods else set())
            # the threads also run an uncalibrated window's calibration windows, as --threads does
            options = PipelineOptions(seed=seed, frontend=FrontendOptions(threads=threads))
            runs = {m: linea_on_graph(inputs, replace(options, method=m), (scene.R, scene.C), refine=ba)
                    for m in METHODS[1:] if m in wanted}
            if "auto" in linea_methods:
                runs["auto"] = dict(runs[pick])  # auto runs its pick with the same options: the same run
            if glomap:  # the very same matches and two-view geometries, through one COLMAP database
                with tempfile.TemporaryDirectory() as tmp:
                    db = Path(tmp) / "matches.db"
                    write_database(inputs.graph, db)
                    # the ground-truth K is a calibration, which Linea holds fixed: so does GLOMAP (issue 19);
                    # a long window's global BA runs past the peers' default 600 s, so the bound grows with it
                    runs["glomap"] = peer_row(run_peer("glomap", db, None, inputs.graph.names, seed=seed,
                                                       refine_intrinsics=not calibrated,
                                                       timeout_s=max(600.0, 3.0 * inputs.graph.n_images)),
                                              (scene.R, scene.C))
            if from_truth:
                runs[TRUTH_START] = ba_from_truth(inputs, PipelineOptions(seed=seed), (scene.R, scene.C))
            for method in methods:
                row = dict(runs[method], window=window, seed=seed, method=method, auto_pick=pick,
                           baseline_spread_deg=why["baseline_spread_deg"], collinear_fraction=why["collinear_fraction"])
                rows.append(row)
                err = row.get("position_error_before_ba", row.get("reprojection_px_before_ba", float("nan")))
                after = row.get("position_error", row.get("reprojection_px", float("nan")))
                print(f"{window} seed {seed} {method}: registered {row['registered_fraction']:.2f}, before BA "
                      f"{err:.4f}, after {after:.4f}, {row['seconds']:.1f} s{' (' + row['error'] + ')' if 'error' in row else ''}",
                      flush=True)
    return rows


def summary(rows: list[dict], calibrated: bool) -> list[dict]:
    """One row per window and method: medians over the seeds."""
    key = "position_error_before_ba" if calibrated else "reprojection_px_before_ba"
    out = []
    for window in dict.fromkeys(r["window"] for r in rows):
        for method in dict.fromkeys(r["method"] for r in rows):
            rs = [r for r in rows if r["window"] == window and r["method"] == method]
            before = [r[key] for r in rs if key in r]
            picks = sorted({r["auto_pick"] for r in rs})
            out.append({"window": window, "method": method if method != "auto" else f"auto ({', '.join(picks)})",
                        "spread": median([r["baseline_spread_deg"] for r in rs]),
                        "registered": median([r["registered_fraction"] for r in rs]),
                        "error": median(before) if before else float("nan"),
                        "error_after": median([r.get("position_error" if calibrated else "reprojection_px", float("nan"))
                                               for r in rs]),
                        "seconds": median([r["seconds"] for r in rs]), "failed": sum("error" in r for r in rs)})
    return out


def _window(text: str) -> str:
    """SEQUENCE:FIRST:FRAMES, checked as argparse reads it."""
    import argparse

    from ..synthetic import KITTI_POSES

    parts = text.split(":")
    if len(parts) != 3 or not (parts[1].isdigit() and parts[2].isdigit()) or int(parts[2]) < 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SEQUENCE:FIRST:FRAMES, e.g. 06:750:300 (3 frames or more)")
    poses = KITTI_POSES / f"{parts[0]}.txt"
    if not poses.is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: no KITTI poses {poses}")
    have = sum(1 for _ in poses.open())
    if int(parts[1]) + int(parts[2]) > have:
        raise argparse.ArgumentTypeError(f"{text!r}: sequence {parts[0]} has {have} poses")
    return text


def add_parser(sub):
    p = sub.add_parser("auto", help="what --method auto picks on straight and turning KITTI windows, against VC and R4")
    p.add_argument("--windows", nargs="+", type=_window, default=list(WINDOWS), help="SEQUENCE:FIRST:FRAMES of KITTI poses")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--uncalibrated", action="store_true", help="fundamental matrices, no K")
    p.add_argument("--ba", action="store_true", help="also bundle-adjust (and upgrade uncalibrated models)")
    p.add_argument("--glomap", action="store_true", help="also run GLOMAP on the same matches (calibrated)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                   help="Linea's methods to run (auto runs its pick)")
    p.add_argument("--ba-from-truth", action="store_true",
                   help="also a row of Linea's BA started from the true cameras (calibrated, with --ba): how far the "
                        "observations themselves pin the cameras down")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="worker processes for the scenes' RANSAC and "
                   "the calibration windows")
    p.add_argument("--out", default="benchmark-auto", help="folder for results.json")
    p.set_defaults(func=main)


def main(a) -> int:
    calibrated = not a.uncalibrated
    rows = run(a.windows, a.seeds, calibrated, a.ba, a.threads, a.glomap and calibrated,
               a.ba_from_truth and a.ba and calibrated, a.methods)
    table = summary(rows, calibrated)
    unit = "pos. err. (m)" if calibrated else "reproj. (px)"
    columns = [("window", "window", 0), ("method", "method", 0), ("spread", "baseline spread (deg)", 1),
               ("registered", "registered", 2), ("error", f"{unit} before BA", 4)]
    if a.ba:
        columns.append(("error_after", f"{unit} after BA", 4))
    columns += [("seconds", "time (s)", 1), ("failed", "failed", 0)]
    print("\n" + markdown_table(table, columns))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", {"calibrated": calibrated, "seeds": a.seeds, "rows": rows, "summary": table})
    print(f"\nresults: {out / 'results.json'}")
    return 0
