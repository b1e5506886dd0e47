"""`linea benchmark synthetic`: Linea against GLOMAP, Theia (and COLMAP) on the same synthetic matches.

Scenes (all with known ground truth):
- mixed: a collinear run of 10 cameras joined to a general-position group of 10;
- kitti: 20 cameras on the straightest stretch of a real KITTI trajectory;
- stress: 40 forward-moving cameras, 300 points for the whole sequence, 1.5 px
  noise and 30 % outlier matches (the regime of EVALUATION.md);
- scaling: KITTI trajectories of n = 20 ... 2000 cameras, Linea VC against GLOMAP.
Every method gets the same keypoints, matches and two-view geometries (written
to one COLMAP database for the peers).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..tracks import build_tracks
from ..pipeline import Inputs, PipelineOptions
from ..synthetic import MeasureOptions, SceneOptions, make_scene, measure
from .averaging import straightest_window
from .common import linea_on_graph, markdown_table, median, peer_row, plot, with_method, write_json
from .peers import LABELS, PEERS, run_peer

SCENES = {
    "mixed": dict(scene=dict(layout="mixed", n_cameras=20, n_points=2000), noise=0.5, outliers=0.1),
    "kitti": dict(scene=dict(layout="kitti", n_cameras=20, n_points=2000), noise=0.5, outliers=0.1),
    "stress": dict(scene=dict(layout="kitti", n_cameras=40, n_points=300), noise=1.5, outliers=0.3),
}


def prepare(scene_kw: dict, noise: float, outliers: float, seed: int, max_pairs: int | None = None):
    if scene_kw.get("layout") == "kitti":
        seq, start = straightest_window(scene_kw["n_cameras"])
        scene_kw = dict(scene_kw, kitti_sequence=seq, kitti_start=start)
    scene = make_scene(SceneOptions(seed=seed, **scene_kw))
    graph = measure(scene, MeasureOptions(noise_px=noise, outlier_fraction=outliers, calibrated=True, seed=seed,
                                          max_pairs_per_image=max_pairs))
    return scene, graph


def compare(scene, graph, methods, peers, repeats: int, workdir: Path, seed: int) -> list[dict]:
    """One row per method: medians over `repeats` runs, with errors and ratios against GLOMAP."""
    from ..io.colmap_db import write_database

    truth = (scene.R, scene.C)
    inputs = Inputs("synthetic", workdir, graph, build_tracks(graph), "ground-truth K")
    db = workdir / "matches.db"
    if peers and not db.exists():
        write_database(graph, db)
    rows = []
    for method in methods:
        runs = [linea_on_graph(inputs, with_method(PipelineOptions(seed=seed), method), truth) for _ in range(repeats)]
        rows.append(_summary(f"Linea {method.upper()}", runs))
    for peer in peers:
        # the ground-truth K is a calibration, which Linea holds fixed: so do the peers
        runs = [peer_row(run_peer(peer, db, None, graph.names, seed=seed + k, refine_intrinsics=False), truth)
                for k in range(repeats)]
        rows.append(_summary(LABELS[peer], runs))
    ref = next((r for r in rows if r["method"] == "GLOMAP"), None)
    for r in rows:
        if ref is not None and r is not ref:
            r["error_ratio_vs_glomap"] = r.get("position_error", np.nan) / ref.get("position_error", np.nan)
            r["time_ratio_vs_glomap"] = r.get("seconds", np.nan) / ref.get("seconds", np.nan)
    return rows


def _summary(name: str, runs: list[dict]) -> dict:
    keys = {k for r in runs for k, v in r.items() if isinstance(v, (int, float, np.floating))}
    row = {"method": name, "repeats": len(runs)}
    for k in sorted(keys):
        row[k] = median(r.get(k) for r in runs)
    errs = [r["position_error"] for r in runs if "position_error" in r]
    if len(errs) > 1:
        row["position_error_spread"] = float(np.max(errs) - np.min(errs))
    failures = [r["error"] for r in runs if "error" in r]
    if failures:
        row["failed"] = f"{len(failures)}/{len(runs)}: {failures[0][:80]}"
    return row


COLUMNS = [("method", "method", 0), ("registered_fraction", "registered", 2),
           ("position_error_before_ba", "pos. err. before BA", 3), ("position_error", "pos. err. after BA", 3),
           ("rotation_error_deg", "rot. err. (deg)", 3), ("reprojection_px", "reproj. (px)", 3),
           ("seconds", "time (s)", 2), ("error_ratio_vs_glomap", "err / GLOMAP", 2),
           ("time_ratio_vs_glomap", "time / GLOMAP", 2), ("repeats", "repeats", 0)]


def add_parser(sub):
    p = sub.add_parser("synthetic", help="mixed, KITTI-trajectory and stress scenes, and a scaling sweep, against GLOMAP")
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    p.add_argument("--sizes", type=int, nargs="*", default=[20, 100, 500, 2000], help="scaling sweep (empty: skip)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmark-synthetic", help="folder for results.json and the plots")
    p.set_defaults(func=main)


def _scaling_plots(out: Path, rows: list[dict]) -> None:
    sizes = sorted({r["n"] for r in rows})
    series_t, series_e = {}, {}
    for label in ("Linea VC", "GLOMAP"):
        rs = [next(r for r in rows if r["n"] == n and r["method"] == label) for n in sizes]
        series_t[label] = (sizes, [r.get("seconds", np.nan) for r in rs])
        series_e[label] = (sizes, [r.get("position_error", np.nan) for r in rs])
    plot(out / "scaling_time.png", series_t, "cameras", "time (s)", "Time against n (log-log)", loglog=True)
    plot(out / "scaling_error.png", series_e, "cameras", "mean position error (m)", "Error against n", loglog=True)


def main(a) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"scenes": {}, "scaling": []}
    for name in a.scenes:
        cfg = SCENES[name]
        scene, graph = prepare(dict(cfg["scene"]), cfg["noise"], cfg["outliers"], a.seed)
        methods = ["vc", "r4", "gesfm"]
        peers = list(PEERS) if name == "stress" else ["glomap", "theia"]
        with tempfile.TemporaryDirectory() as tmp:
            rows = compare(scene, graph, methods, peers, a.repeats, Path(tmp), a.seed)
        base = float(np.linalg.norm(np.diff(scene.C, axis=0), axis=1).mean())
        results["scenes"][name] = {"rows": rows, "config": cfg, "mean_baseline_m": base}
        print(f"\n### {name}: {cfg['scene']['n_cameras']} cameras, {cfg['scene']['n_points']} points, "
              f"{cfg['noise']} px noise, {int(100 * cfg['outliers'])} % outlier matches (mean baseline {base:.2f} m)\n")
        print(markdown_table(rows, COLUMNS), flush=True)
    write_json(out / "results.json", results)
    if a.sizes:
        print("\n### scaling: Linea VC against GLOMAP on KITTI trajectories\n")
        for n in a.sizes:
            scene, graph = prepare(dict(layout="kitti", n_cameras=n, n_points=60 * n), 0.5, 0.1, a.seed, max_pairs=8)
            with tempfile.TemporaryDirectory() as tmp:
                rows = compare(scene, graph, ["vc"], ["glomap"], a.repeats, Path(tmp), a.seed)
            for r in rows:
                r["n"] = n
            results["scaling"].extend(rows)
            print(markdown_table(rows, [("n", "n", 0)] + COLUMNS), flush=True)
            _scaling_plots(out, results["scaling"])  # after every size: a long sweep cut short keeps what it measured
            write_json(out / "results.json", results)
    print(f"\nresults: {out / 'results.json'}")
    return 0
