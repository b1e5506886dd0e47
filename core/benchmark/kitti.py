"""`linea benchmark kitti SNIPPET_DIR`: Linea VC and R4 against GLOMAP, COLMAP and Theia on real KITTI frames.

The snippet folder is laid out like ../shared/data/kitti06_frames000-050
(calib.txt, poses.txt, image_l/). Its frames are split into non-overlapping
sub-sequences of each size; features and matches are computed once per
sub-sequence into one COLMAP database, and every method runs on that same
database. Position errors are in metres after a similarity alignment
(EVALUATION.md); over sub-sequences, the mean of the per-sub-sequence means
(paper Table 1) and their median (Table 8).

The comparison covers the same work on both sides: Linea's time runs from
the database the peers read (its input stage reads it back: matches, the
baseline screen, tracks) to the finished model; on calibrated input the
peers hold the calibration fixed, as Linea holds a calibration file's; and
a ratio to GLOMAP is taken over the sub-sequences where both made a model,
with failures counted apart.
"""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..evaluate import mean_of_means
from ..frontend.run import FrontendOptions
from ..io.images import natural_key
from ..pipeline import Intrinsics, PipelineOptions, load_input
from .common import (linea_on_graph, markdown_table, median, peer_row, plot, ratio_where_both_succeeded, with_method,
                     write_json)
from .peers import LABELS, PEERS, run_peer

# The paper's numbers for KITTI 06 (Tables 1 and 3): position error before BA (m), and
# the uncalibrated reprojection error after BA (px), per sub-sequence size.
PAPER_06 = {"calibrated": {"vc": {5: 0.03, 10: 0.10, 20: 0.21}, "r4": {5: 0.16, 10: 0.28, 20: 0.76}},
            "uncalibrated": {"vc": {5: 0.12, 10: 0.15, 20: 0.17}, "r4": {5: 0.12, 10: 0.15, 20: 0.17}}}


def subsequences(n_frames: int, size: int) -> list[range]:
    return [range(s, s + size) for s in range(0, n_frames - size + 1, size)]


def read_snippet(root: Path) -> tuple[list[Path], np.ndarray]:
    """A snippet folder's frames (image_l/, naturally sorted) and ground-truth poses (n, 3, 4)."""
    frames = sorted((root / "image_l").iterdir(), key=lambda p: natural_key(p.name))
    return frames, np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)


@contextmanager
def subsequence_input(frames: list[Path], poses: np.ndarray, sub: range, options: PipelineOptions):
    """The frames `sub` in a temporary folder, read by Linea: yields (inputs, truth, folder, database).

    truth is (R, C) of the frames read, from the snippet's poses (n, 3, 4).
    """
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        folder.mkdir()
        for i in sub:
            (folder / frames[i].name).symlink_to(frames[i].resolve())
        db = Path(tmp) / "database.db"
        inputs = load_input(folder, options, cache=db)
        idx = [int(Path(nm).stem) for nm in inputs.graph.names]
        yield inputs, (np.swapaxes(poses[idx, :, :3], 1, 2), poses[idx, :, 3]), folder, db


def add_parser(sub):
    p = sub.add_parser("kitti", help="KITTI sub-sequences: Linea VC and R4 against GLOMAP, COLMAP incremental and Theia")
    p.add_argument("snippet", help="folder with calib.txt, poses.txt and image_l/")
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--uncalibrated", action="store_true", help="withhold the calibration from every method")
    p.add_argument("--max-subsequences", type=int, default=0, help="use at most this many per size (0: all)")
    p.add_argument("--repeats", type=int, default=1, help="timing repeats per sub-sequence (medians)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="benchmark-kitti")
    p.set_defaults(func=main)


def main(a) -> int:
    root = Path(a.snippet)
    frames, poses = read_snippet(root)
    calibrated = not a.uncalibrated
    mode = "calibrated" if calibrated else "uncalibrated"
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    base = PipelineOptions(intrinsics=Intrinsics("file", file=str(root / "calib.txt")) if calibrated else Intrinsics("none"),
                           frontend=FrontendOptions(threads=a.threads))
    methods = ["vc", "r4"]
    labels = {"vc": "Linea VC", "r4": "Linea R4", **LABELS}
    per_size = {}
    for size in a.sizes:
        subs = subsequences(len(frames), size)
        if a.max_subsequences:
            subs = subs[: a.max_subsequences]
        runs = {k: [] for k in labels}
        for sub in subs:
            with subsequence_input(frames, poses, sub, base) as (inputs, truth, folder, db):
                for m in methods:  # from the database the peers read, input stage included
                    rs = [linea_on_graph(inputs, with_method(base, m), truth, cache=db) for _ in range(a.repeats)]
                    runs[m].append(_merge(rs))
                for peer in PEERS:  # a calibration held fixed, as Linea holds it
                    rs = [peer_row(run_peer(peer, db, folder, inputs.graph.names, refine_intrinsics=not calibrated),
                                   truth) for _ in range(a.repeats)]
                    runs[peer].append(_merge(rs))
        rows = []
        for key, label in labels.items():
            rs = runs[key]
            row = {"method": label, "size": size, "subsequences": len(rs), "repeats": a.repeats}
            for metric in ("position_error_before_ba", "position_error", "rotation_error_deg", "reprojection_px",
                           "reprojection_px_before_ba", "registered_fraction", "seconds", "focal_px"):
                vals = [r.get(metric, np.nan) for r in rs]
                mm = mean_of_means(vals)
                row[metric] = mm["mean"]
                row[metric + "_median"] = mm["median"]
            row["failed"] = sum("error" in r or r.get("registered_fraction", 0) == 0 for r in rs)
            paper = PAPER_06[mode].get(key, {}).get(size)
            if paper is not None:
                row["paper_kitti06"] = paper
            rows.append(row)
        score = "position_error"
        for key, r in zip(labels, rows):
            if key != "glomap":  # over the sub-sequences where both made a model
                r["error_ratio_vs_glomap"], r["compared_with_glomap"] = ratio_where_both_succeeded(
                    runs[key], runs["glomap"], score)
                r["time_ratio_vs_glomap"], _ = ratio_where_both_succeeded(runs[key], runs["glomap"], "seconds", score)
        per_size[size] = rows
        cols = [("method", "method", 0), ("size", "cams", 0), ("subsequences", "subseq.", 0),
                ("registered_fraction", "registered", 2)]
        if calibrated:
            cols += [("position_error_before_ba", "pos. before BA (m)", 3), ("paper_kitti06", "paper (before BA)", 2),
                     ("position_error", "pos. after BA (m)", 3), ("position_error_median", "median of means", 3)]
        else:
            cols += [("reprojection_px", "reproj. after BA (px)", 3), ("paper_kitti06", "paper (px)", 2),
                     ("focal_px", "focal (px)", 1), ("position_error", "pos. after BA (m)", 3)]
        cols += [("reprojection_px", "reproj. (px)", 3), ("seconds", "time (s)", 2),
                 ("error_ratio_vs_glomap", "err / GLOMAP", 2), ("time_ratio_vs_glomap", "time / GLOMAP", 2),
                 ("compared_with_glomap", "both made a model", 0), ("failed", "failed", 0)]
        print(f"\n### KITTI {root.name}, {mode}, {size}-frame sub-sequences\n")
        print(markdown_table(rows, cols), flush=True)
    write_json(out / "results.json", {"mode": mode, "snippet": str(root), "sizes": per_size})
    key = "position_error" if calibrated else "reprojection_px"
    series = {}
    for label in labels.values():
        xs = [s for s in a.sizes]
        ys = [next(r for r in per_size[s] if r["method"] == label).get(key, np.nan) for s in xs]
        series[label] = (xs, ys)
    plot(out / f"kitti_{mode}_error.png", series, "cameras per sub-sequence",
         "mean position error (m)" if calibrated else "mean reprojection error (px)", f"KITTI {root.name}, {mode}")
    print(f"\nresults: {out / 'results.json'}")
    return 0


def _merge(rs: list[dict]) -> dict:
    """Repeats of one sub-sequence: the first run's errors, the median time."""
    row = dict(rs[0])
    row["seconds"] = median(r.get("seconds") for r in rs)
    return row
