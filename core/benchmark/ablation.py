"""`linea benchmark ablation`: what each stage adds, measured on the same inputs through every configuration.

Calibrated configurations: R4, VC, VC without its virtual cameras, VC with
its collinear triplets averaged as well (not only through their virtual
cameras, see `solver.averages_collinear_triplets`), and VC
and GESFM with the paper's eq. 8 in place of the paired spectrum, each
through the paper's chain alone (`--refine none`: averaged tensors -> cameras
per triplet -> stitching) and with the refinement steps added one at a time
(`rotations`: measured pair rotations and rotation averaging; `tracks`: also
the centre re-solve from all tracks, the default).
Both also run VC's cover on the measured tensors, not averaged (each block
held at its measurement), which is what the averaging itself adds to.
Uncalibrated configurations: R4, VC, VC without virtual cameras, VC with its
collinear triplets left out of the averaging, and GPSFM (there is no track
re-solve without a calibration).

Inputs: the synthetic line / kitti / mixed scenes over several seeds
(calibrated and uncalibrated), real KITTI sub-sequences (calibrated; SIFT
matches computed once per sub-sequence) and track files (uncalibrated). Each
configuration reports errors before and after BA, its time, and which step
gave the cameras that were kept. Medians over seeds, with their spread, and for
each configuration with virtual cameras, on how many runs they lowered or raised
the error against the same configuration without them.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..evaluate import mean_of_means
from ..frontend.run import FrontendOptions
from ..tracks import build_tracks
from ..pipeline import Inputs, Intrinsics, PipelineOptions, load_input
from ..solver import REFINE_STEPS
from .common import linea_on_graph, markdown_table, median, plot_panels, write_json
from .kitti import PAPER_06, read_snippet, subsequence_input, subsequences
from .synthetic import prepare

SCENES = ("line", "kitti", "mixed")
# label: (method, virtual cameras, GESFM's essential constraints, collinear triplets averaged too, ADMM iteration cap)
METHODS = {"R4": ("r4", "auto", "spectral", "auto", None), "VC": ("vc", "on", "spectral", "auto", None),
           "VC, no virtual cameras": ("vc", "off", "spectral", "auto", None),
           # no ADMM iteration: the recovery and stitching of VC's cover on the measured blocks, which is what
           # the averaging is measured against
           "measured tensors, not averaged": ("vc", "off", "spectral", "auto", 0)}
CALIBRATED = {**METHODS, "VC, collinear triplets averaged": ("vc", "on", "spectral", "on", None),
              "VC, eq. 8": ("vc", "on", "eq8", "auto", None),
              "GESFM": ("gesfm", "auto", "spectral", "auto", None), "GESFM, eq. 8": ("gesfm", "auto", "eq8", "auto", None)}
UNCALIBRATED = {**METHODS, "VC, collinear triplets not averaged": ("vc", "on", "spectral", "off", None),
                "GPSFM": ("gpsfm", "auto", "spectral", "auto", None)}
METRICS = ("position_error_before_ba", "position_error", "reprojection_px_before_ba", "reprojection_px",
           "registered_fraction", "seconds", "seconds_before_ba")


def configurations(calibrated: bool) -> list[tuple[str, PipelineOptions]]:
    """(label, options) of every configuration for calibrated or uncalibrated input."""
    out = []
    for label, (method, virtual, constraints, collinear, cap) in (CALIBRATED if calibrated else UNCALIBRATED).items():
        for step in REFINE_STEPS if calibrated else ("none",):
            options = PipelineOptions(method=method, intrinsics=Intrinsics("auto" if calibrated else "none"))
            averaging = replace(options.solver.averaging, essential_constraints=constraints,
                                max_iterations=options.solver.averaging.max_iterations if cap is None else cap)
            options = replace(options, solver=replace(options.solver, virtual_cameras=virtual, refine=step,
                                                      averaging=averaging, average_collinear_triplets=collinear))
            out.append((f"{label}, refine {step}" if calibrated else label, options))
    return out


def add_parser(sub):
    p = sub.add_parser("ablation", help="every configuration (R4, VC with and without virtual cameras, GESFM/GPSFM, "
                                        "refinement steps) on the same inputs")
    p.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES), help="synthetic scenes (empty: none)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--cameras", type=int, default=20)
    p.add_argument("--kitti", help="a KITTI snippet folder (calib.txt, poses.txt, image_l/)")
    p.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20], help="KITTI sub-sequence sizes")
    p.add_argument("--max-subsequences", type=int, default=0, help="KITTI: at most this many per size (0: all)")
    p.add_argument("--tracks", nargs="*", default=[], help="track files (.mat) or folders of them")
    p.add_argument("--no-ba", action="store_true", help="errors before BA only: no BA, no metric upgrade (much faster)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="benchmark-ablation")
    p.set_defaults(func=main)


def _synthetic(scene: str, n: int, seed: int, calibrated: bool) -> tuple[Inputs, tuple | None]:
    s, graph = prepare(dict(layout=scene, n_cameras=n, n_points=100 * n), 0.5, 0.1, seed)
    if not calibrated:
        graph.K, graph.E = None, None
    return Inputs("synthetic", Path("."), graph, build_tracks(graph), "ground truth" if calibrated else "none"), (s.R, s.C)


def _run_all(inputs, truth, calibrated: bool, ba: bool) -> dict[str, dict]:
    return {label: linea_on_graph(inputs, options, truth, refine=ba) for label, options in configurations(calibrated)}


def _summarise(name: str, runs: list[dict[str, dict]], paper: dict | None = None) -> list[dict]:
    """One row per configuration: medians (and spread of the before-BA error) over the runs of one input."""
    rows = []
    for label in runs[0]:
        rs = [r[label] for r in runs]
        row = {"input": name, "configuration": label, "runs": len(rs),
               "failed": sum("error" in r or r.get("registered_fraction", 0) == 0 for r in rs)}
        for k in METRICS:
            vals = [r.get(k, np.nan) for r in rs]
            if np.isfinite(vals).any():
                row[k] = mean_of_means(vals)["mean"] if paper is not None else median(vals)
        before = [r["position_error_before_ba"] for r in rs if np.isfinite(r.get("position_error_before_ba", np.nan))]
        if len(before) > 1:
            row["before_ba_spread"] = float(np.max(before) - np.min(before))
        sources = [r.get("cameras_from") for r in rs if r.get("cameras_from")]
        if sources:
            row["cameras_from"] = max(set(sources), key=sources.count)
        row.update(_against_no_virtual_cameras(label, runs))
        if paper is not None and label == "VC, refine none":  # the paper's numbers are its chain's, nothing else's
            row["paper_before_ba"] = paper.get("vc")
        elif paper is not None and label == "R4, refine none":
            row["paper_before_ba"] = paper.get("r4")
        rows.append(row)
    return rows


PAIRED = ("position_error_before_ba", "reprojection_px_before_ba", "position_error")
TIE = 1e-3  # relative


def _against_no_virtual_cameras(label: str, runs: list[dict[str, dict]]) -> dict:
    """For a configuration with virtual cameras: on how many runs (seeds, sub-sequences) its error is lower,
    and on how many higher, than that of the same configuration without them, per metric. A median and a
    spread over seeds hide the pairing that the seeds give: the same input, with and without. Errors within
    TIE of each other count as neither (the track re-solve lands both on the same centres to 1e-6)."""
    with_virtual = (label == "VC" or label.startswith("VC, ")) and "no virtual cameras" not in label and "eq. 8" not in label
    if not with_virtual:
        return {}
    step = label[label.index(", refine"):] if ", refine" in label else ""
    twin = "VC, no virtual cameras" + step  # the same refinement step; how collinear triplets are averaged does
    # not arise without virtual cameras
    out = {}
    for k in PAIRED:
        pairs = [(r[label].get(k, np.nan), r[twin].get(k, np.nan)) for r in runs if twin in r]
        pairs = [(a, b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
        if pairs:
            lower = sum(a < b - TIE * max(a, b) for a, b in pairs)
            higher = sum(b < a - TIE * max(a, b) for a, b in pairs)
            out[f"{k}_lower_with_virtual"] = f"{lower} lower, {higher} higher, of {len(pairs)}"
    return out


COLUMNS_CAL = [("input", "input", 0), ("configuration", "configuration", 0), ("registered_fraction", "registered", 2),
               ("position_error_before_ba", "pos. before BA (m)", 4), ("before_ba_spread", "spread", 4),
               ("position_error_before_ba_lower_with_virtual", "lower with virtual cameras", 0),
               ("paper_before_ba", "paper (before BA)", 2), ("position_error", "pos. after BA (m)", 4),
               ("cameras_from", "cameras from", 0), ("seconds_before_ba", "time before BA (s)", 2),
               ("seconds", "time (s)", 2), ("failed", "failed", 0)]
COLUMNS_UNCAL = [("input", "input", 0), ("configuration", "configuration", 0), ("registered_fraction", "registered", 2),
                 ("reprojection_px_before_ba", "reproj. before BA (px)", 3),
                 ("reprojection_px_before_ba_lower_with_virtual", "lower with virtual cameras", 0),
                 ("reprojection_px", "reproj. after BA (px)", 3), ("position_error", "pos. after BA (m)", 4),
                 ("position_error_lower_with_virtual", "lower with virtual cameras, after BA", 0),
                 ("seconds_before_ba", "time before BA (s)", 2), ("seconds", "time (s)", 2), ("failed", "failed", 0)]


def main(a) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ba = not a.no_ba
    results = {"bundle_adjustment": ba, "seeds": a.seeds, "calibrated": [], "uncalibrated": []}

    def report(kind, rows, title):
        results[kind].extend(rows)
        print(f"\n### {title}\n")
        print(markdown_table(rows, COLUMNS_CAL if kind == "calibrated" else COLUMNS_UNCAL), flush=True)
        write_json(out / "results.json", results)  # after every input: a long run cut short keeps what it measured

    for calibrated in (True, False):
        kind = "calibrated" if calibrated else "uncalibrated"
        for scene in a.scenes:
            runs = [_run_all(*_synthetic(scene, a.cameras, seed, calibrated), calibrated, ba) for seed in a.seeds]
            report(kind, _summarise(f"{scene} (synthetic)", runs),
                   f"{scene}, {a.cameras} cameras, 0.5 px, 10 % outlier matches, {kind}, seeds {a.seeds}")
    if a.kitti:
        _kitti(a, report, ba)
    files = []
    for p in map(Path, a.tracks):
        files += sorted(p.glob("*.mat")) if p.is_dir() else [p]
    for f in files:
        inputs = load_input(f, PipelineOptions())
        report("uncalibrated", _summarise(f.stem, [_run_all(inputs, None, False, ba)]), f"{f.stem} (track file)")
    _plot(out, results["calibrated"])
    print(f"\nresults: {out / 'results.json'}")
    return 0


def _kitti(a, report, ba: bool) -> None:
    root = Path(a.kitti)
    frames, poses = read_snippet(root)
    base = PipelineOptions(intrinsics=Intrinsics("file", file=str(root / "calib.txt")), frontend=FrontendOptions(threads=a.threads))
    for size in a.sizes:
        subs = subsequences(len(frames), size)[: a.max_subsequences or None]
        runs = []
        for sub in subs:
            with subsequence_input(frames, poses, sub, base) as (inputs, truth, _, _):
                runs.append(_run_all(inputs, truth, True, ba))
        paper = {m: PAPER_06["calibrated"][m].get(size) for m in ("vc", "r4")}
        report("calibrated", _summarise(f"KITTI {root.name}, {size} frames", runs, paper),
               f"KITTI {root.name}, {size}-frame sub-sequences ({len(subs)}), calibrated; mean of per-sub-sequence means")


def _plot(out: Path, rows: list[dict]) -> None:
    """Before-BA position error against the refinement steps: one panel per input, one line per configuration."""
    panels = {}
    for name in dict.fromkeys(r["input"] for r in rows):
        series = {}
        for label in CALIBRATED:
            ys = [next((r.get("position_error_before_ba", np.nan) for r in rows
                        if r["input"] == name and r["configuration"] == f"{label}, refine {s}"), np.nan)
                  for s in REFINE_STEPS]
            if np.isfinite(ys).any():
                series[label] = (list(range(len(REFINE_STEPS))), ys)
        panels[name] = series
    title = "What each stage adds (calibrated)"
    heads = {name.split(", ")[0] for name in panels}
    if len(heads) == 1 and all(", " in name for name in panels):  # "KITTI x, 5 frames", ...: x goes in the title
        title = f"{title}: {heads.pop()}"
        panels = {name.split(", ", 1)[1]: series for name, series in panels.items()}
    if panels:
        plot_panels(out / "ablation.png", panels, "refinement (each adds to the one before)",
                    "position error before BA (m)", title, logy=True, xticks=list(REFINE_STEPS))
