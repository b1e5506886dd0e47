"""`linea benchmark averaging`: how averaging and recovery scale with the number of cameras.

Cameras sit on the straightest stretch of a real KITTI trajectory of each
length (chosen by the smallest lateral spread), with facade and ground
points, 0.5 px noise and RANSAC-estimated tensors, calibrated (E) and
uncalibrated (F). Reports the triplet count, ADMM iterations, wall time per
stage and the error before BA: positions calibrated, the model's
reprojection error uncalibrated. "avg+rec" is everything from the cover to
the models (virtual cameras, the ADMM, and all of `recover_models`: the
triplets' cameras, stitching, each model's centre re-solve and points); the
cover and the import of the modules are timed apart.
"""

from __future__ import annotations

import json
import time

import numpy as np

from ..evaluate import pose_errors
from ..synthetic import KITTI_POSES, MeasureOptions, SceneOptions, make_scene, measure


def straightest_window(n: int, sequences=("00", "06", "07")) -> tuple[str, int]:
    """(sequence, start) of the n-frame window with the smallest lateral spread."""
    best = (np.inf, "00", 0)
    for seq in sequences:
        C = np.loadtxt(KITTI_POSES / f"{seq}.txt").reshape(-1, 3, 4)[:, :, 3]
        for start in range(0, max(len(C) - n, 0) + 1, max(n // 4, 1)):
            w = C[start:start + n]
            if len(w) < n:
                continue
            sv = np.linalg.svd(w - w.mean(0), compute_uv=False)
            ratio = sv[1] / max(sv[0], 1e-12)
            if ratio < best[0]:
                best = (ratio, seq, start)
    return best[1], best[2]


def make_input(n: int, calibrated: bool = True, seed: int = 0, noise: float = 0.5):
    """The scene, its measured graph and tracks for n cameras (built once, timed many times)."""
    from ..tracks import build_tracks

    seq, start = straightest_window(n)
    scene = make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=60 * n, seed=seed,
                                    kitti_sequence=seq, kitti_start=start))
    graph = measure(scene, MeasureOptions(noise_px=noise, calibrated=calibrated, seed=seed, max_pairs_per_image=8))
    return scene, graph, build_tracks(graph), (seq, start)


def run_size(data, method: str) -> dict:
    """One timed run of the solver's chain on `data`: cover, virtual cameras, ADMM, and recover_models whole."""
    from ..graph.cover import build_cover
    from ..solver import SolverOptions, add_virtual_cameras, average_tensors, recover_models

    scene, graph, tracks, (seq, start) = data
    n = graph.n_images
    calibrated = graph.calibrated
    options = SolverOptions()
    t = {}
    t0 = time.perf_counter()
    cover = build_cover(graph, method, options.cover)
    t["cover"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    virtual = add_virtual_cameras(graph, tracks, cover, calibrated, options) if method == "vc" else None
    t["virtual"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    avg = average_tensors(graph, cover, virtual, options)
    t["admm"] = time.perf_counter() - t0
    stages = {}
    t0 = time.perf_counter()
    models = recover_models(graph, tracks, avg, options, timings=stages)
    t["recovery"] = time.perf_counter() - t0  # all of it: triplets, stitching, each model's centres and points
    t["triplets"] = stages.get("recovery", 0.0)
    t["stitching"] = stages.get("stitching", 0.0)
    t["models"] = t["recovery"] - t["triplets"] - t["stitching"]
    m = models[0] if models else None
    err = pose_errors(m.R, m.C, m.registered, scene.R, scene.C) if m is not None and m.metric else None
    reprojection = m.mean_reprojection_error() if m is not None and len(m.points) else None
    base = float(np.linalg.norm(np.diff(scene.C, axis=0), axis=1).mean())
    return {
        "n": n, "method": method, "calibrated": bool(calibrated), "kitti_sequence": seq, "kitti_start": start,
        "pairs": int(len(graph.pairs)), "triplets": int(len(avg.triplets)),
        "virtual_cameras": 0 if virtual is None else int(virtual.n),
        "iterations": int(avg.result.iterations), "converged": bool(avg.result.converged),
        "time_s": t, "registered": 0 if m is None else int(m.n_registered),
        "mean_position_error_m": None if err is None else err.mean_position,
        "mean_reprojection_error_px": reprojection, "mean_baseline_m": base,
    }


def import_seconds(repeats: int = 3) -> float:
    """Median wall time of a fresh interpreter importing the solver's chain (paid once per run)."""
    import subprocess
    import sys

    code = ("import time; t = time.perf_counter(); import core.solver, core.graph.cover; "
            "print(time.perf_counter() - t)")
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
            for _ in range(repeats)]
    return float(np.median(runs))


def add_parser(sub):
    p = sub.add_parser("averaging", help="averaging + recovery time and error against the number of cameras")
    p.add_argument("--sizes", type=int, nargs="+", default=[20, 100, 500])
    p.add_argument("--methods", nargs="+", default=["r4", "vc"], choices=["r4", "vc", "gesfm"])
    p.add_argument("--modes", nargs="+", default=["calibrated", "uncalibrated"], choices=["calibrated", "uncalibrated"])
    p.add_argument("--repeats", type=int, default=3, help="timing repeats; the table shows medians")
    p.add_argument("--json", help="also write every number to this file")
    p.add_argument("--threads", type=int, default=0, help="threads for the averaging's batches (default: all cores)")
    p.set_defaults(func=main)
    return p


def main(a) -> int:
    from ..batched import set_threads, threads
    from ..parallel import thread_count

    set_threads(thread_count(a.threads))
    rows = []
    print(f"importing the solver: {import_seconds():.2f} s (median of 3 fresh interpreters; not in the table); "
          f"{threads()} thread(s) for the averaging's batches\n")
    print("| mode | method | n | triplets | virtual | ADMM iters | cover s | virtual cams s | ADMM s | recovery s "
          "(triplets / stitching / models) | avg+rec s | registered | error before BA |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for mode in a.modes:
        calibrated = mode == "calibrated"
        inputs = {n: make_input(n, calibrated=calibrated) for n in a.sizes}
        for method in a.methods:
            for n in a.sizes:
                runs = [run_size(inputs[n], method) for _ in range(a.repeats)]
                med = {k: float(np.median([r["time_s"][k] for r in runs])) for k in runs[0]["time_s"]}
                total = float(np.median([r["time_s"]["virtual"] + r["time_s"]["admm"] + r["time_s"]["recovery"]
                                         for r in runs]))
                r = dict(runs[0], time_s_median=med, averaging_and_recovery_s=total, repeats=a.repeats,
                         threads=threads())
                rows.append(r)
                if calibrated:
                    e = r["mean_position_error_m"]
                    quality = "-" if e is None else f"{e:.3f} m (baseline {r['mean_baseline_m']:.2f})"
                else:
                    e = r["mean_reprojection_error_px"]
                    quality = "-" if e is None else f"{e:.2f} px"
                iters = f"{r['iterations']}" + ("" if r["converged"] else " (cap)")
                print(f"| {mode} | {method} | {n} | {r['triplets']} | {r['virtual_cameras']} | {iters} | "
                      f"{med['cover']:.3f} | {med['virtual']:.3f} | {med['admm']:.3f} | {med['recovery']:.3f} "
                      f"({med['triplets']:.3f} / {med['stitching']:.3f} / {med['models']:.3f}) | {total:.3f} | "
                      f"{r['registered']}/{n} | {quality} |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0
