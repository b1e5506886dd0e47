"""Shared pieces of the benchmarks: Linea on a prepared input, rows, tables, JSON and plots."""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..evaluate import pose_errors


def median(values) -> float:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{digits}f}"


def markdown_table(rows: list[dict], columns: list[tuple[str, str, int]]) -> str:
    """columns: (key, header, digits)."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(fmt(r.get(k), d) if not isinstance(r.get(k), str) else r[k] for k, _, d in columns) + " |"
            for r in rows]
    return "\n".join([head, sep, *body])


def write_json(path: Path, data) -> None:
    def plain(o):
        if isinstance(o, dict):
            return {str(k): plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        if isinstance(o, np.ndarray):
            return plain(o.tolist())
        if isinstance(o, (np.floating, float)):
            return None if not math.isfinite(float(o)) else float(o)
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, Path):
            return str(o)
        return o

    path = Path(path)  # written beside and renamed: a benchmark stopped mid-write leaves the last whole file
    part = path.with_name(path.name + ".part")
    part.write_text(json.dumps(plain(data), indent=2) + "\n")
    part.replace(path)


def linea_on_graph(inputs, options, truth=None, refine: bool = True, cache=None) -> dict:
    """Run Linea's stages after the input stage; errors before and after BA when truth is given.

    With `cache` (the database the front end wrote for `inputs.path`, which the peers read too), the
    input stage runs as well, from that database: the row's time then covers the same work as a peer's
    timed call, from the database's matches to the finished model. Without `refine` the run stops before
    BA (and before the metric upgrade of uncalibrated input), and the row has no after-BA figures.
    """
    from .. import pipeline

    t0 = time.perf_counter()
    try:
        given = {} if cache is not None else {"inputs": inputs}
        r = pipeline.run(inputs.path, options, cache=cache, stop_after=None if refine else "recovery", **given)
    except Exception as e:  # the method cannot reconstruct this input: a failed row
        return {"error": f"{type(e).__name__}: {e}", "seconds": time.perf_counter() - t0, "registered_fraction": 0.0}
    n = inputs.graph.n_images
    m1, m0 = r.models[0], r.models_before_ba[0]  # each model with its own before BA
    row = {"method_used": r.method, "seconds": r.timings["total"],
           "seconds_before_ba": sum(r.timings[s] for s in ("cover", "averaging", "recovery")),
           "seconds_calibration": r.timings.get("calibration", 0.0),  # a long uncalibrated input's windows
           "registered_fraction": m1.n_registered / n, "n_models": len(r.models),
           "reprojection_px_before_ba": m0.mean_reprojection_error(),
           "triplets": int(r.cover.kept.sum()),
           "virtual_cameras": 0 if r.averaged.virtual is None else int(r.averaged.virtual.n),
           "cameras_from": m0.info.get("cameras_from"), "resolve_shape_change": m0.info.get("resolve_shape_change")}
    if truth is not None and m0.metric:
        row["position_error_before_ba"] = pose_errors(m0.R, m0.C, m0.registered, *truth).mean_position
    if not refine:
        return row
    row["reprojection_px"] = m1.mean_reprojection_error()
    if m1.K is not None and m1.metric:
        row["focal_px"] = float(np.median(m1.K[m1.registered, 0, 0]))
    if truth is not None and m1.metric:
        e = pose_errors(m1.R, m1.C, m1.registered, *truth)
        row["position_error"] = e.mean_position
        row["rotation_error_deg"] = e.mean_rotation
    return row


def ba_from_truth(inputs, options, truth) -> dict:
    """Where Linea's BA ends from the true cameras, on all the input's tracks: a reference for a row after BA.

    Along a straight road the cost has a flat valley (a slow drift of scale), and where BA ends in it
    depends on where it starts: on a 300-frame straight KITTI window, BA from the true cameras ended
    0.034 m off at a lower cost than BA from Linea's start, which ended 0.007 m off. This row says how far
    the observations themselves pin the cameras down, so that a difference between methods after BA can
    be read against it. The points are triangulated with the true cameras and held to 4 px, as BA's rounds
    hold them; then the same two rounds as `linea reconstruct` run.
    """
    from ..geometry import projection_from_pose
    from ..model import Model
    from ..pipeline import refine
    from ..recovery.triangulate import to_euclidean, triangulate
    from ..refine.filtering import clean

    R, C = truth
    g, t = inputs.graph, inputs.tracks
    t0 = time.perf_counter()
    registered = np.bincount(t.image, minlength=g.n_images) > 0
    P = projection_from_pose(g.K, R, C)
    X = to_euclidean(triangulate(P, t, registered)[0])
    finite = np.all(np.isfinite(X), axis=1)
    t, X = t.select(finite), X[finite]
    start = clean(Model(list(g.names), g.sizes.copy(), registered, P, X, t, K=g.K.copy(), R=R.copy(), C=C.copy(),
                        metric=True), max_error_px=4.0)
    m = refine([start], options)[0][0]
    e = pose_errors(m.R, m.C, m.registered, R, C)
    return {"seconds": time.perf_counter() - t0, "registered_fraction": m.n_registered / g.n_images,
            "reprojection_px": m.mean_reprojection_error(), "position_error": e.mean_position,
            "rotation_error_deg": e.mean_rotation}


def ratio_where_both_succeeded(rows: list[dict], peer_rows: list[dict], metric: str,
                               success: str | None = None) -> tuple[float, int]:
    """Mean of `metric` over the runs (sub-sequences) where both sides have `success` (default: `metric`),
    divided by the peer's mean over the same runs, and how many runs that is: a failure of either side is
    counted apart, not averaged in."""
    ok = lambda rs, key: np.array([np.isfinite(r.get(key, np.nan)) for r in rs], bool)  # noqa: E731
    both = ok(rows, success or metric) & ok(peer_rows, success or metric)
    a = np.array([r.get(metric, np.nan) for r in rows], float)[both]
    b = np.array([r.get(metric, np.nan) for r in peer_rows], float)[both]
    if not both.any() or b.mean() == 0:
        return float("nan"), int(both.sum())
    return float(a.mean() / b.mean()), int(both.sum())


def peer_row(result, truth=None) -> dict:
    n = len(result.registered)
    row = {"seconds": result.seconds, "registered_fraction": float(result.registered.sum()) / n,
           "reprojection_px": result.mean_reprojection_error_px, "n_models": result.n_models}
    if result.error:
        row["error"] = result.error
    if np.isfinite(result.focal).any():
        row["focal_px"] = float(np.nanmedian(result.focal))
    if truth is not None and result.registered.sum() >= 2:
        R, C = truth
        e = pose_errors(result.R, result.C, result.registered, R, C)
        row["position_error"] = e.mean_position
        row["rotation_error_deg"] = e.mean_rotation
    return row


def plot(path: Path, series: dict, xlabel: str, ylabel: str, title: str, loglog: bool = False,
         logy: bool = False, xticks: list[str] | None = None) -> bool:
    """A line plot of {label: (x, y)}; False when matplotlib is missing (an optional extra)."""
    return plot_panels(path, {title: series}, xlabel, ylabel, title, loglog, logy, xticks)


def plot_panels(path: Path, panels: dict, xlabel: str, ylabel: str, title: str, loglog: bool = False,
                logy: bool = False, xticks: list[str] | None = None) -> bool:
    """Line plots side by side, {panel title: {label: (x, y)}}, on one y axis; a label has one colour in all."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    labels = list(dict.fromkeys(label for series in panels.values() for label in series))
    cmap = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")
    colour = {label: cmap(k % cmap.N) for k, label in enumerate(labels)}
    crowded = len(labels) > 6  # then the legend goes beside the axes, not over the lines
    n = len(panels)
    width = (6 if n == 1 else 3.6 * n) + (3 if crowded else 0)
    fig, axes = plt.subplots(1, n, figsize=(width, 4.5 if crowded else 4), dpi=120, sharey=True, squeeze=False)
    for ax, (name, series) in zip(axes[0], panels.items()):
        for label, (x, y) in series.items():
            ax.plot(x, y, "o-", label=label, color=colour[label])
        if loglog:
            ax.set_xscale("log")
        if loglog or logy:
            ax.set_yscale("log")
        if xticks is not None:
            ax.set_xticks(range(len(xticks)), xticks)
        ax.set_xlabel(xlabel)
        ax.set_title(name if n > 1 else title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel(ylabel)
    if n > 1:
        fig.suptitle(title)
    handles = [plt.Line2D([], [], marker="o", color=colour[label], label=label) for label in labels]
    if crowded:
        axes[0, -1].legend(handles=handles, fontsize="x-small", loc="upper left", bbox_to_anchor=(1.02, 1.0),
                           borderaxespad=0)
    else:
        axes[0, -1].legend(handles=handles, fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def with_method(options, method: str):
    return replace(options, method=method)
