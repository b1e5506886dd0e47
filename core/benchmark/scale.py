"""`linea benchmark scale`: time and peak memory per stage as the input grows.

Two inputs, both on KITTI trajectories with ground truth:
- an image folder of `--images` frames rendered by pycolmap's
  `synthesize_images` (a feature patch at each visible point), run through
  the whole pipeline from SIFT on;
- track-level scenes of `--cameras` n = 250 ... 2000 (measured matches and
  two-view geometries, no pixels), run from the triplet cover on.
Memory is the resident set of Linea's process and its worker processes,
sampled every 50 ms. The growth exponent of a stage is the slope of log time
against log n; the first stage steeper than n^1.25 is named.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..errors import ReconstructionError
from ..evaluate import pose_errors
from ..frontend.run import FrontendOptions
from ..pipeline import STAGES, Inputs, Intrinsics, PipelineOptions
from .averaging import straightest_window
from .common import markdown_table, plot, write_json

SUPERLINEAR = 1.25
_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20 if hasattr(os, "sysconf") else 4096 / 2**20


def _tree_rss_mb(root: int) -> float:
    """Resident memory of `root` and its descendants (Linux /proc), in MiB."""
    parent, rss = {}, {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the process ended while we looked
            continue
        pid = int(entry.name)
        parent[pid], rss[pid] = int(fields[1]), int(fields[21]) * _PAGE_MB
    total, todo = 0.0, [root]
    children: dict[int, list[int]] = {}
    for pid, ppid in parent.items():
        children.setdefault(ppid, []).append(pid)
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0.0)
        todo.extend(children.get(pid, []))
    return total


class StageMonitor:
    """Peak memory per stage: a sampling thread, told the current stage by the pipeline's stage events."""

    def __init__(self, interval_s: float = 0.05):
        self.stage = "input"
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval_s,), daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def enter(self, stage: str) -> None:
        self._sample()
        self.stage = stage

    def on_stage(self, event) -> None:
        if event.kind == "started":
            self.enter(event.stage)

    def _sample(self) -> None:
        mb = _tree_rss_mb(os.getpid())
        self.peak[self.stage] = max(self.peak.get(self.stage, 0.0), mb)

    def _run(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            self._sample()


def _trajectory_scene(n: int, points_per_camera: int, seed: int):
    from ..synthetic import SceneOptions, make_scene

    seq, start = straightest_window(n)
    return make_scene(SceneOptions(layout="kitti", n_cameras=n, n_points=points_per_camera * n, seed=seed,
                                   kitti_sequence=seq, kitti_start=start))


def render_folder(scene, folder: Path) -> tuple[Path, Path]:
    """The scene's images (pycolmap.synthesize_images) in folder/images, and folder/K.txt."""
    import pycolmap

    from ..tracks import Tracks
    from ..io.colmap_model import to_pycolmap
    from ..model import Model

    n = scene.n_cameras
    point, cam = np.nonzero(scene.visible.T)  # sorted by point: one track per point
    xy = scene.project()[cam, point]
    tracks = Tracks(track=point, image=cam, keypoint=np.arange(len(point)), xy=xy, n_tracks=len(scene.points))
    truth = Model(names=[f"{i:06d}.png" for i in range(n)], sizes=scene.sizes, registered=np.ones(n, bool),
                  P=scene.P, points=scene.points, tracks=tracks, K=scene.K, R=scene.R, C=scene.C, metric=True)
    images = folder / "images"
    images.mkdir(parents=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), to_pycolmap(truth), str(images))
    K_file = folder / "K.txt"
    np.savetxt(K_file, scene.K[0])
    return images, K_file


def _row(label: str, n: int, timings: dict, peak: dict, model, truth, extra: dict | None = None) -> dict:
    """A table row; `truth` starts with the true (R, C)."""
    row = {"input": label, "n": n, "peak_mb": max(peak.values(), default=np.nan)}
    for stage in STAGES:
        row[f"{stage}_s"] = timings.get(stage, np.nan)
        row[f"{stage}_mb"] = peak.get(stage, np.nan)
    row["total_s"] = sum(v for k, v in timings.items() if k in STAGES)
    row["registered_fraction"] = model.n_registered / n
    if model.metric:
        row["position_error"] = pose_errors(model.R, model.C, model.registered, *truth[:2]).mean_position
    row.update(extra or {})
    return row


def run_images(n: int, seed: int, threads: int, workdir: Path) -> dict:
    from .. import pipeline

    scene = _trajectory_scene(n, 150, seed)
    t = time.perf_counter()
    images, K_file = render_folder(scene, workdir)
    render_s = time.perf_counter() - t
    options = PipelineOptions(intrinsics=Intrinsics("file", file=str(K_file)), seed=seed,
                              frontend=FrontendOptions(threads=threads))
    with StageMonitor() as mon:
        result = pipeline.run(images, options, cache=workdir / "database.db", on_stage=mon.on_stage)
    return _row("image folder", n, result.timings, mon.peak, result.models[0], (scene.R, scene.C),
                {"render_s": render_s, "method": result.method})


def _track_input(n: int, seed: int, threads: int, calibrated: bool):
    """A track-level scene's measured graph and tracks as Inputs, and its true (R, C, K)."""
    from .. import pipeline
    from ..tracks import build_tracks
    from ..synthetic import MeasureOptions, measure

    scene = _trajectory_scene(n, 60, seed)
    graph = measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, calibrated=calibrated, seed=seed,
                                          max_pairs_per_image=8, threads=threads))
    graph = pipeline.screen_baselines(graph)  # as load_input does: the trajectory may stand still
    inputs = Inputs("synthetic", Path("."), graph, build_tracks(graph), "ground-truth K" if calibrated else "none")
    return inputs, (scene.R, scene.C, scene.K)


def run_tracks(n: int, seed: int, method: str = "auto", threads: int = 1, calibrated: bool = True) -> dict:
    """One track-level scene through the pipeline; uncalibrated, from fundamental matrices to the metric upgrade.

    The scene is made in a process of its own, which hands over only its result. Making it peaks at 10.5 GiB
    at 2000 cameras, and the freed heap stayed resident: 4.7 GiB for 2.0 GiB of scene, graph and tracks,
    which the memory of every stage then counted as Linea's.
    """
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from .. import pipeline

    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        inputs, truth = pool.submit(_track_input, n, seed, threads, calibrated).result()
    graph = inputs.graph
    # the threads run an uncalibrated scene's calibration windows too, as the command line's --threads does
    options = PipelineOptions(seed=seed, method=method, frontend=FrontendOptions(threads=threads))
    label = "tracks" if calibrated else "tracks, uncalibrated"
    t0 = time.perf_counter()
    with StageMonitor() as mon:
        try:
            r = pipeline.run(inputs.path, options, inputs=inputs, on_stage=mon.on_stage)
        except ReconstructionError as e:  # a failed row, with how far it got, not the end of the benchmark
            return {"input": label, "n": n, "registered_fraction": 0.0, "total_s": time.perf_counter() - t0,
                    "peak_mb": max(mon.peak.values(), default=np.nan), "failed_in": mon.stage, "error": str(e),
                    **{f"{s}_mb": mon.peak.get(s, np.nan) for s in STAGES}}
    timings = {s: r.timings[s] for s in ("calibration", "cover", "averaging", "recovery", "bundle_adjustment")}
    m = r.models[0]
    extra = {"method": r.method, "pairs": len(graph.pairs), "no_baseline_pairs": len(graph.info["no_baseline_pairs"]),
             "triplets": int(r.cover.kept.sum()), "calibrated": calibrated,
             "reprojection_px": r.reprojection([m])["mean_px"]}  # over all observations, as EVALUATION.md counts
    if not calibrated:
        extra["focal_error"] = float(np.median(m.K[m.registered, 0, 0]) / truth[2][0, 0, 0] - 1.0)
    return _row(label, n, timings, mon.peak, m, truth, extra)


def growth(rows: list[dict]) -> dict[str, float]:
    """Least-squares slope of log time against log n, per stage (stages under 0.05 s everywhere are left out)."""
    n = np.log([r["n"] for r in rows])
    out = {}
    for stage in STAGES:
        t = np.array([r.get(f"{stage}_s", np.nan) for r in rows], float)
        ok = np.isfinite(t) & (t > 0)
        if ok.sum() >= 2 and np.nanmax(t) >= 0.05:
            out[stage] = float(np.polyfit(n[ok], np.log(t[ok]), 1)[0])
    return out


COLUMNS = [("input", "input", 0), ("n", "cameras", 0), ("method", "method", 0)] + [
    (f"{s}_s", f"{s.replace('bundle_adjustment', 'BA')} s", 2) for s in STAGES] + [
    ("total_s", "total s", 1), ("peak_mb", "peak MiB", 0), ("registered_fraction", "registered", 2),
    ("reprojection_px", "reproj. (px)", 3), ("position_error", "pos. err. (m)", 3)]
MEMORY = [("input", "input", 0), ("n", "cameras", 0)] + [
    (f"{s}_mb", f"{s.replace('bundle_adjustment', 'BA')} MiB", 0) for s in STAGES]


def add_parser(sub):
    p = sub.add_parser("scale", help="time and peak memory per stage for a rendered image folder and "
                                     "track-level scenes up to thousands of cameras")
    p.add_argument("--images", type=int, default=300, help="frames in the rendered image folder (0: skip)")
    p.add_argument("--cameras", type=int, nargs="*", default=[250, 500, 1000, 2000], help="track-level scene sizes")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                   help="worker processes for the front end and the scenes' two-view RANSAC")
    p.add_argument("--method", default="auto", choices=["auto", "vc", "r4", "gesfm"],
                   help="method for the track-level scenes (one method keeps the growth exponents comparable)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="track-level scenes from fundamental matrices, self-calibrated (the image folder keeps its K)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmark-scale", help="folder for results.json and the plot")
    p.set_defaults(func=main)


def main(a) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    if a.images:
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(run_images(a.images, a.seed, a.threads, Path(tmp)))
        print(markdown_table(rows[-1:], COLUMNS), flush=True)
    track_rows = []
    for n in a.cameras:
        track_rows.append(run_tracks(n, a.seed, a.method, a.threads, calibrated=not a.uncalibrated))
        print(markdown_table(track_rows[-1:], COLUMNS), flush=True)
        # each size can take an hour: the rows so far are on disk before the next starts
        write_json(out / "results.json", {"rows": rows + track_rows, "complete": False})
    rows += track_rows
    print("\n### time per stage\n\n" + markdown_table(rows, COLUMNS))
    print("\n### peak memory per stage (process and workers)\n\n" + markdown_table(rows, MEMORY))
    slopes = growth(track_rows) if len(track_rows) >= 2 else {}
    if slopes:
        print("\n### growth exponent (time ~ n^k, track-level scenes)\n")
        picked = sorted({r["method"] for r in track_rows if "method" in r})
        if len(picked) > 1:
            print(f"(auto picked {', '.join(picked)} at different sizes, so these mix methods: give --method)\n")
        print("| stage | k |\n|---|---|\n" + "\n".join(f"| {s} | {k:.2f} |" for s, k in slopes.items()))
        steep = [s for s in STAGES if slopes.get(s, 0.0) > SUPERLINEAR]
        print(f"\nfirst stage steeper than n^{SUPERLINEAR}: {steep[0] if steep else 'none'}")
        sizes = [r["n"] for r in track_rows]
        plot(out / "scale_time.png", {s: (sizes, [r.get(f"{s}_s", np.nan) for r in track_rows]) for s in slopes},
             "cameras", "time (s)", "Time per stage against n (log-log)", loglog=True)
    write_json(out / "results.json", {"rows": rows, "growth_exponents": slopes, "complete": True})
    print(f"\nresults: {out / 'results.json'}")
    return 0
