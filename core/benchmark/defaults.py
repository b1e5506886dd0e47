"""`linea benchmark defaults`: each tuned constant checked again on data that did not choose it.

The constants and the data that chose them (`CHOSEN_ON`): the ADMM's data
weight and tolerance on real KITTI 06 frames and synthetic windows of KITTI
06's straightest stretch, the number of spanning trees of an essential cover
on KITTI 06 frames, the cover's absolute triplet error bound on House, and
the bound on a re-solve's change of its triplets' shapes on synthetic KITTI
06 and 00 trajectories. Here each is set a factor of about three either
side of its default, one at a time, everything else at its default, on:

- synthetic windows over the poses of KITTI 00 and 07, at a quarter, half
  and three quarters of each sequence (calibrated; 0.5 px noise, 10 %
  outlier matches, 60 points per camera, 8 pairs per image);
- Strecha's Herz-Jesu P8 (real images, its K.txt, its reference poses);
- the track files other than House (uncalibrated).

Each input runs once per seed (its synthetic scene and the solver's random
choices). Calibrated inputs run twice per setting: the default pipeline with BA, and
the paper's chain alone (VC with its virtual cameras, `refine none`, no BA),
where the averaged tensors decide the result. The shape bound is a
threshold, not a weight, so it is not swept: every calibrated run reports
how far each centre re-solve changed its triplets' shapes, which is the
margin of the re-solves that were kept below the bound.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..pipeline import Inputs, PipelineOptions, load_input
from ..solver import SHAPE_FACTOR
from .common import linea_on_graph, markdown_table, median, write_json

# (group in SolverOptions, field): the values tried, and which input kinds they apply to
SWEEPS = {
    ("averaging", "data_weight"): ((0.003, 0.01, 0.03), ("calibrated", "uncalibrated")),
    ("averaging", "tolerance"): ((1e-4, 1e-5, 1e-6), ("calibrated", "uncalibrated")),
    ("cover", "n_trees_e"): ((2, 3, 5), ("calibrated",)),
    ("cover", "max_error"): ((0.01, 0.02, 0.04), ("calibrated", "uncalibrated")),
}
CHOSEN_ON = {
    "data_weight": "real KITTI 06 frames 0-29, synthetic KITTI 06 windows",
    "tolerance": "real KITTI 06 frames 0-29, synthetic KITTI 06 windows",
    "n_trees_e": "real KITTI 06 frames 0-29",
    "max_error": "House (track file)",
    "SHAPE_FACTOR": "synthetic KITTI 06 (500 frames) and 00 (2000 frames) trajectories",
}
WINDOWS = ("00:1135:30", "00:2270:30", "00:3405:30", "07:275:30", "07:550:30", "07:825:30")
TRACK_FILES = ("Corridor", "Drinking Fountain", "Gustav Vasa", "Jonas Ahls", "Nijo", "Park Gate")
HERZ_JESU = "strecha_herzjesu_p8/images"
PAPER_CHAIN = dict(virtual_cameras="on", refine="none")  # with method VC


def add_parser(sub):
    p = sub.add_parser("defaults", help="each tuned constant set either side of its default, on data that did not "
                                        "choose it")
    p.add_argument("--data", default="../shared/data", help="folder with strecha_herzjesu_p8 and gpsfm_tracks")
    p.add_argument("--windows", nargs="*", default=list(WINDOWS), help="SEQUENCE:FIRST:FRAMES of KITTI poses")
    p.add_argument("--tracks", nargs="*", default=list(TRACK_FILES), help="track file names under DATA/gpsfm_tracks")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="benchmark-defaults")
    p.set_defaults(func=main)


def settings() -> list[tuple[str, tuple[str, str] | None, object, tuple[str, ...]]]:
    """(label, (group, field) or None for the defaults, value, input kinds) of every run."""
    out = [("defaults", None, None, ("calibrated", "uncalibrated"))]
    for (group, name), (values, kinds) in SWEEPS.items():
        default = getattr(getattr(PipelineOptions().solver, group), name)
        out += [(f"{name} = {v:g}", (group, name), v, kinds) for v in values if v != default]
    return out


def with_setting(options: PipelineOptions, key: tuple[str, str] | None, value, **solver) -> PipelineOptions:
    """`options` with one constant changed (key None: none) and the given SolverOptions fields."""
    s = replace(options.solver, **solver)
    if key is not None:
        group, name = key
        s = replace(s, **{group: replace(getattr(s, group), **{name: value})})
    return replace(options, solver=s)


def _calibrated_inputs(a, seed: int) -> list[tuple[str, Inputs, tuple, float]]:
    """(name, inputs, truth (R, C), unit of the position error in metres)."""
    from ..io.images import list_images
    from .auto import window_input
    from .reference import median_spacing, read_reference

    out = []
    for w in a.windows:
        scene, inputs = window_input(w, seed, True, a.threads)
        out.append((f"KITTI {w}", inputs, (scene.R, scene.C), 1.0))
    folder = Path(a.data) / HERZ_JESU
    if folder.is_dir():
        inputs = load_input(folder, PipelineOptions(seed=seed))
        R, C, _ = read_reference(folder, list_images(folder).names)
        out.append(("Herz-Jesu P8 (spacings)", inputs, (R, C), median_spacing(C)))
    return out


def _row(run: dict, unit: float) -> dict:
    keys = ("registered_fraction", "seconds", "reprojection_px", "error", "cameras_from", "resolve_shape_change")
    row = {k: run.get(k) for k in keys}
    for k in ("position_error_before_ba", "position_error"):
        if run.get(k) is not None:
            row[k] = run[k] / unit
    return row


def main(a) -> int:
    files = [Path(a.data) / "gpsfm_tracks" / f"{stem}.mat" for stem in a.tracks]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:  # before hours of runs, not after them
        raise SystemExit(f"linea benchmark defaults: track file not found: {', '.join(missing)}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"chosen_on": CHOSEN_ON, "shape_factor": SHAPE_FACTOR, "seeds": a.seeds, "runs": []}
    for seed in a.seeds:  # each input once per seed: its synthetic scene, and the solver's random choices
        base = PipelineOptions(seed=seed)
        for name, inputs, truth, unit in _calibrated_inputs(a, seed):
            for label, key, value, kinds in settings():
                if "calibrated" not in kinds:
                    continue
                default = _row(linea_on_graph(inputs, with_setting(base, key, value), truth), unit)
                paper = _row(linea_on_graph(inputs, with_setting(replace(base, method="vc"), key, value, **PAPER_CHAIN),
                                            truth, refine=False), unit)
                results["runs"].append(dict(input=name, seed=seed, kind="calibrated", setting=label, default=default,
                                            paper_chain=paper))
                print(f"{name}, seed {seed}, {label}: default {default.get('position_error')}, paper chain "
                      f"{paper.get('position_error_before_ba')}, re-solves' shape change "
                      f"{default.get('resolve_shape_change')}", flush=True)
            write_json(out / "results.json", results)
        for f in files:
            inputs = load_input(f, base)
            for label, key, value, kinds in settings():
                if "uncalibrated" not in kinds:
                    continue
                run = _all_observations(inputs, with_setting(base, key, value))
                results["runs"].append(dict(input=f.stem, seed=seed, kind="uncalibrated", setting=label, default=run))
                print(f"{f.stem}, seed {seed}, {label}: {run.get('reprojection_px_all')} px over all observations, "
                      f"registered {run.get('registered_fraction')}", flush=True)
            write_json(out / "results.json", results)
    tables = summary_tables(results["runs"])
    (out / "tables.md").write_text(tables + "\n")
    print("\n" + tables + f"\n\nresults: {out / 'results.json'}")
    return 0


def _all_observations(inputs: Inputs, options: PipelineOptions) -> dict:
    """An uncalibrated run with BA, its error over all observations of the registered images."""
    from .. import pipeline

    try:
        r = pipeline.run(inputs.path, options, inputs=inputs)
    except Exception as e:  # a setting that breaks the input: a failed run, not the end of the sweep
        return {"error": f"{type(e).__name__}: {e}", "registered_fraction": 0.0}
    m = r.models[0]  # the largest, as `linea benchmark tracks` measures it
    return {"registered_fraction": m.n_registered / inputs.graph.n_images, "seconds": r.timings["total"],
            "reprojection_px_all": r.reprojection([m])["mean_px"]}


# (run part, metric, header): the error each input kind is judged by
METRICS = (("default", "position_error", "default pipeline after BA"),
           ("paper_chain", "position_error_before_ba", "paper's chain before BA"),
           ("default", "reprojection_px_all", "uncalibrated, px over all observations after BA"))


def summary_tables(runs: list[dict]) -> str:
    """Per metric: each setting's error over the inputs as a ratio to the defaults' (median, and the range),
    and on how many inputs it is lower and higher than the defaults (differences within 1 % count as neither)."""
    lines = []
    for part, metric, title in METRICS:
        ref = {(r["input"], r["seed"]): r[part].get(metric) for r in runs if r["setting"] == "defaults" and part in r}
        rows = []
        for label in dict.fromkeys(r["setting"] for r in runs):
            mine = [r for r in runs if r["setting"] == label and part in r and ref.get((r["input"], r["seed"])) not in (None, 0)]
            ratios = np.array([r[part][metric] / ref[(r["input"], r["seed"])] for r in mine if r[part].get(metric) is not None])
            if not len(ratios) or label == "defaults":
                continue
            rows.append({"setting": label, "runs": len(ratios), "failed": len(mine) - len(ratios),
                         "median": median(ratios),
                         "range": f"{ratios.min():.3f} to {ratios.max():.3f}",
                         "lower / higher": f"{int(np.sum(ratios < 0.99))} / {int(np.sum(ratios > 1.01))}"})
        if rows:
            lines += [f"#### {title}: error against the defaults' (ratio)", "",
                      markdown_table(rows, [("setting", "setting", 0), ("runs", "runs", 0), ("failed", "failed", 0),
                                            ("median", "median ratio", 3), ("range", "range", 0),
                                            ("lower / higher", "lower / higher", 0)]), ""]
    lines += ["", shape_margin(runs)]
    return "\n".join(lines)


def shape_margin(runs: list[dict]) -> str:
    """How far the centre re-solves of the default runs changed their triplets' shapes, against the bound."""
    kept, not_kept = [], []  # not kept: over the bound, or within it but reprojecting worse than the one kept
    for r in (r for r in runs if r["kind"] == "calibrated" and r["setting"] == "defaults"):
        d = r["default"]
        for source, change in (d.get("resolve_shape_change") or {}).items():
            (kept if source == d.get("cameras_from") else not_kept).append(change)
    if not kept and not not_kept:
        return "No centre re-solve ran."
    above = sum(c > SHAPE_FACTOR for c in not_kept)
    return (f"Centre re-solves of the calibrated runs, against the bound SHAPE_FACTOR = {SHAPE_FACTOR:g} on the change "
            f"of their triplets' shapes: {len(kept)} kept (largest change {max(kept, default=float('nan')):.3f}, "
            f"median {median(kept):.3f}); {len(not_kept)} not kept, {above} of them over the bound "
            f"(changes {', '.join(f'{c:.3f}' for c in sorted(not_kept)) or '-'}).")
