"""What a run decided and why, as plain records: what the views, the triplet inspector and the match viewer show.

The app draws and formats; it never redoes core's decisions. Everything it
displays about a `pipeline.Result` (camera roles, per-pair and per-triplet
residuals after averaging, a triplet's epipoles, the 3-view match behind
its virtual camera, why it was kept or dropped) comes from here, computed
with the same functions and settings the run used, so the graph, the cover,
the 3D scene and the inspector agree with each other and with the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import pipeline
from .evaluate import align_similarity
from .geometry import camera_centre, homogeneous, rotation_angle_deg, skew
from .graph.collinearity import triplet_epipoles
from .graph.triplet_graph import triplet_keys, triplets_sharing_a_pair
from .nview import PairBlocks
from .solver import virtual_camera_matches
from .tracks import triplet_correspondences

__all__ = ["registered", "camera_roles", "model_index_of_cameras", "centres", "virtual_centres", "virtual_of_triplet",
           "averaged_pairs", "pair_residuals", "PairRecord", "pair_record", "pair_matches", "cover_edges",
           "triplet_averaging_residuals", "TripletRecord", "triplet_record", "LineScale", "line_scale",
           "models_without_virtual_cameras", "VirtualEffect", "virtual_effect", "epipole_pixels"]


# ---------------------------------------------------------------------------
# cameras


def registered(result) -> np.ndarray:
    """(n,) whether some model registered each image."""
    return pipeline.registered_images(result.models, result.inputs.graph.n_images)


def camera_roles(result) -> list[str]:
    """'collinear' (in a kept collinear triplet), 'normal' (registered) or 'unregistered', per image."""
    n = result.inputs.graph.n_images
    reg = registered(result)
    c = result.cover
    col = np.zeros(n, bool)
    sel = c.kept & c.collinear
    if sel.any():
        col[np.unique(c.triplets[sel])] = True
    return ["unregistered" if not reg[i] else "collinear" if col[i] else "normal" for i in range(n)]


def placements(result) -> list[str]:
    """How each image's camera was placed: 'triplets', 'points' (resected by P3P), 'pair' (anchored on a verified
    pair, `refine.resection`) or '' (not registered), from the model that registered it."""
    which = model_index_of_cameras(result)
    out = []
    for i, k in enumerate(which):
        info = result.models[k].info if k >= 0 else {}
        out.append("" if k < 0 else "pair" if i in info.get("anchored", []) else
                   "points" if i in info.get("resected", []) else "triplets")
    return out


def model_index_of_cameras(result) -> np.ndarray:
    """(n,) index of the model that registered each image, -1 if none."""
    out = -np.ones(result.inputs.graph.n_images, int)
    for k, m in enumerate(result.models):
        out[m.registered & (out < 0)] = k
    return out


def centres(model) -> np.ndarray:
    """(n, 3) camera centres of a model (NaN where unregistered); from P when C is absent (projective)."""
    if model.C is not None:
        return np.asarray(model.C, float)
    C = np.full((model.n_images, 3), np.nan)
    ids = np.flatnonzero(model.registered)
    if len(ids):
        v = camera_centre(np.asarray(model.P)[ids])  # (k, 4)
        finite = np.abs(v[:, 3]) > 1e-12
        C[ids[finite]] = v[finite, :3] / v[finite, 3:]
    return C


def virtual_centres(model) -> tuple[np.ndarray, np.ndarray]:
    """(node ids (V,), centres (V, 3)) of the virtual cameras placed in this model (calibrated only)."""
    nodes = np.asarray(model.info.get("virtual_nodes", []), int)
    C = np.asarray(model.info.get("virtual_centres", []), float).reshape(-1, 3)
    if len(C) != len(nodes):
        return np.zeros(0, int), np.zeros((0, 3))
    return nodes, C


def virtual_of_triplet(result) -> dict[int, int]:
    """Cover triplet index -> virtual camera index (v, node n + v)."""
    v = result.averaged.virtual
    if v is None:
        return {}
    return {int(k): i for i, k in enumerate(v.anchor)}


# ---------------------------------------------------------------------------
# pairs


def averaged_pairs(result) -> np.ndarray:
    """(P,) bool: pairs of the viewing graph that some averaged triplet uses."""
    g = result.inputs.graph
    a = result.averaged
    used = np.zeros(len(g.pairs), bool)
    t = np.sort(a.triplets[a.averaged], axis=1)
    if len(t) == 0 or len(g.pairs) == 0:
        return used
    pb = PairBlocks(g.n_images, g.pairs, np.zeros((len(g.pairs), 3, 3)))
    for u, w in ((0, 1), (0, 2), (1, 2)):
        real = t[:, w] < g.n_images
        idx = pb.index(t[real, u], t[real, w])
        used[idx[idx >= 0]] = True
    return used


def _unit(b: np.ndarray) -> np.ndarray:
    return b / np.maximum(np.linalg.norm(b, axis=(-2, -1), keepdims=True), 1e-300)


def pair_residuals(result) -> np.ndarray:
    """(P,) tensor residual of each pair after averaging: min over sign of ||Y/|Y| -+ F/|F|||.

    NaN where no averaged triplet uses the pair (averaging left it as measured).
    """
    g = result.inputs.graph
    a = result.averaged
    out = np.full(len(g.pairs), np.nan)
    used = averaged_pairs(result)
    if not used.any():
        return out
    idx_m = a.measured.index(g.pairs[:, 0], g.pairs[:, 1])
    idx_y = a.result.Y.index(g.pairs[:, 0], g.pairs[:, 1])
    p = np.flatnonzero(used & (idx_m >= 0) & (idx_y >= 0))
    F, Y = _unit(a.measured.blocks[idx_m[p]]), _unit(a.result.Y.blocks[idx_y[p]])
    out[p] = np.minimum(np.linalg.norm(Y - F, axis=(1, 2)), np.linalg.norm(Y + F, axis=(1, 2)))
    return out


@dataclass
class PairRecord:
    """One verified pair: its images, its matches, and how far averaging moved its tensor."""

    pair: int
    i: int
    j: int
    names: tuple[str, str]
    n_inliers: int
    n_putative: int | None
    residual: float  # NaN: not averaged


def pair_record(result, p: int, residuals: np.ndarray | None = None) -> PairRecord:
    g = result.inputs.graph
    i, j = map(int, g.pairs[p])
    res = pair_residuals(result) if residuals is None else residuals
    put = None if g.putative is None else int(len(g.putative[p]))
    return PairRecord(p, i, j, (g.names[i], g.names[j]), int(len(g.inliers[p])), put, float(res[p]))


def pair_matches(graph, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel positions of pair p's inliers (xi, xj) and of its rejected putative matches (oi, oj)."""
    i, j = graph.pairs[p]
    inl = graph.inliers[p]
    xi, xj = graph.keypoints[i][inl[:, 0]], graph.keypoints[j][inl[:, 1]]
    if graph.putative is None:
        return xi, xj, np.zeros((0, 2)), np.zeros((0, 2))
    put = graph.putative[p]
    key = lambda m: m[:, 0].astype(np.int64) * (1 << 32) + m[:, 1]  # noqa: E731
    out = put[~np.isin(key(put), key(inl))] if len(put) else put
    return xi, xj, graph.keypoints[i][out[:, 0]], graph.keypoints[j][out[:, 1]]


# ---------------------------------------------------------------------------
# triplets


def cover_edges(result) -> np.ndarray:
    """(E, 2) pairs of cover triplets that share two cameras: the edges of the cover graph, drawn in full."""
    return triplets_sharing_a_pair(result.cover.triplets)


def triplet_averaging_residuals(result) -> np.ndarray:
    """(m,) ||Y_k - F_hat_k|| / ||F_hat_k|| after averaging, per cover triplet; NaN if not averaged."""
    c, a = result.cover, result.averaged
    out = np.full(len(c.triplets), np.nan)
    res = a.result.triplet_residual
    averaged = a.triplets[a.averaged]
    if res is None or len(averaged) == 0 or len(c.triplets) == 0:
        return out
    n = max(int(averaged.max()), int(c.triplets.max())) + 1
    ka, kc = triplet_keys(np.sort(averaged, axis=1), n), triplet_keys(np.sort(c.triplets, axis=1), n)
    order = np.argsort(ka)
    pos = np.minimum(np.searchsorted(ka[order], kc), len(ka) - 1)
    hit = ka[order][pos] == kc
    out[hit] = res[order[pos[hit]]]
    return out


@dataclass
class TripletRecord:
    """Everything the triplet inspector shows about cover triplet k."""

    index: int
    cameras: tuple[int, int, int]
    names: tuple[str, str, str]
    sizes: np.ndarray  # (3, 2)
    kept: bool
    collinear: bool
    reason: str  # the cover's own words for why it was kept, dropped or pruned
    source: str
    calibrated: bool
    angle_cos: float
    angle_cos_threshold: float
    epipole_ratio: float
    epipole_threshold: float
    error: float  # single-triplet ADMM score (NaN: not scored)
    max_error: float
    bad_error_factor: float
    averaging_residual: float  # NaN: not averaged
    virtual: int | None  # virtual camera index, node n + virtual
    virtual_node: int | None
    virtual_centre: np.ndarray | None
    n_matches: int  # 3-view matches (tracks seen in all three images)
    match: np.ndarray | None  # (3, 2) the chosen 3-view correspondence, pixels
    match_track: int | None
    match_is_virtual: bool  # the match that defines the virtual camera (else: the one VC's rule would choose)
    epipoles: np.ndarray  # (3 images, 2 others, 3) homogeneous pixel epipoles
    others: tuple  # per image, the two other camera positions (0, 1, 2) whose epipoles these are
    epipolar_lines: np.ndarray | None  # (3 images, 2 others, 3) lines through the match, from the other views
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 2)))  # a sample of 3-view matches

    @property
    def angle_deg(self) -> float:
        return math.degrees(math.acos(min(max(abs(self.angle_cos), 0.0), 1.0)))

    @property
    def angle_threshold_deg(self) -> float:
        return math.degrees(math.acos(min(max(self.angle_cos_threshold, 0.0), 1.0)))

    @property
    def status(self) -> str:
        if not self.kept:
            return "dropped"
        return "kept, virtual camera" if self.virtual is not None else "kept"


def _chosen_match(result, tri: np.ndarray, v: int | None) -> tuple[np.ndarray | None, int | None]:
    """The 3-view match of triplet `tri` behind virtual camera v, else the one VC's rule would choose."""
    tracks = result.inputs.tracks
    if v is not None:
        o = result.averaged.virtual.obs[v]
        return tracks.xy[o], int(tracks.track[o[0]])
    _, obs, best = virtual_camera_matches(result.inputs.graph, tracks, tri[None], result.options.solver,
                                          result.options.seed)
    if best[0] < 0:
        return None, None
    o = obs[best[0]]
    return tracks.xy[o], int(tracks.track[o[0]])


def _epipolar_lines(F: np.ndarray, tp: np.ndarray, match: np.ndarray) -> np.ndarray:
    Fab, Fac, Fbc = F[tp[0]], F[tp[1]], F[tp[2]]
    xa, xb, xc = (np.r_[m, 1.0] for m in match)
    return np.array([
        [Fab @ xb, Fac @ xc],  # image a: from b, from c
        [Fab.T @ xa, Fbc @ xc],  # image b: from a, from c
        [Fac.T @ xa, Fbc.T @ xb],  # image c: from a, from b
    ])


def triplet_record(result, k: int, sample: int = 150) -> TripletRecord:
    g = result.inputs.graph
    c = result.cover
    tracks = result.inputs.tracks
    tri = np.sort(c.triplets[k]).astype(int)
    a, b, cc = map(int, tri)
    tp = PairBlocks(g.n_images, g.pairs, g.F).triplet_pair_index(tri[None])
    e = triplet_epipoles(g.F, tp)[0]  # (3, 2, 3)
    _, obs = triplet_correspondences(tracks, tri[None], max_per_triplet=0)
    v = virtual_of_triplet(result).get(int(k))
    match, track = _chosen_match(result, tri, v)
    sample_xs = np.zeros((0, 3, 2))
    if len(obs):
        pick = np.random.default_rng(0).choice(len(obs), min(sample, len(obs)), replace=False)
        sample_xs = np.stack([tracks.xy[obs[pick, q]] for q in range(3)], 1)
    vnode = vcentre = None
    if v is not None:
        vnode = g.n_images + v
        for m in result.models:
            nodes, C = virtual_centres(m)
            hit = np.flatnonzero(nodes == vnode)
            if len(hit):
                vcentre = C[hit[0]]
    opts = c.options
    return TripletRecord(
        index=int(k), cameras=(a, b, cc), names=(g.names[a], g.names[b], g.names[cc]), sizes=g.sizes[tri],
        kept=bool(c.kept[k]), collinear=bool(c.collinear[k]), reason=c.reason[k] if k < len(c.reason) else "",
        source=c.source[k] if k < len(c.source) else "", calibrated=bool(g.calibrated),
        angle_cos=float(c.angle_cos[k]), angle_cos_threshold=float(opts.angle_cos_threshold),
        epipole_ratio=float(c.epipole_ratio[k]), epipole_threshold=float(opts.epipole_threshold),
        error=float(c.error[k]), max_error=float(opts.max_error),
        bad_error_factor=float(getattr(opts, "bad_error_factor", 0.0)),
        averaging_residual=float(triplet_averaging_residuals(result)[k]),
        virtual=v, virtual_node=vnode, virtual_centre=vcentre, n_matches=int(len(obs)), match=match,
        match_track=track, match_is_virtual=v is not None, epipoles=e, others=((1, 2), (0, 2), (0, 1)),
        epipolar_lines=None if match is None else _epipolar_lines(g.F, tp[0], match), matches=sample_xs)


@dataclass
class LineScale:
    """A collinear triplet's baseline ratio r = |C_b C_c| / |C_a C_b|, three ways.

    The position along the line is what a collinear triplet's tensors
    cannot give (they fix the directions): it comes from 3-view matches,
    all of them (Linea's recovery) or the one behind a virtual camera. Seen
    side by side with the model's own value, it shows whether the virtual
    camera agreed with the matches, and which of them the model follows.
    """

    from_matches: float  # median over the triplet's 3-view matches
    spread: float  # half their interquartile range
    from_match: float  # the match of its virtual camera (or the one VC would choose)
    in_model: float
    n_matches: int
    model_stage: str  # "before BA" or "after BA"


def _ratios_along_line(model, a: int, b: int, c: int, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Terms (num, den) of r = num / den for each 3-view match xs (k, 3, 2).

    X from images a and b (DLT) with the model's cameras; c slides along the
    model's direction from b to c until it sees X at x_c:
    [x_c]x K R (X - C_b - s u) = 0, linear in s.
    """
    Ca, Cb, Cc = model.C[a], model.C[b], model.C[c]
    base = max(np.linalg.norm(Cb - Ca), 1e-300)
    u = (Cc - Cb) / max(np.linalg.norm(Cc - Cb), 1e-300)
    x = homogeneous(xs)
    rows = np.concatenate([skew(x[:, 0]) @ model.P[a], skew(x[:, 1]) @ model.P[b]], axis=1)
    X = np.linalg.svd(rows)[2][:, -1]
    X = X[:, :3] / np.where(np.abs(X[:, 3:]) > 1e-300, X[:, 3:], np.nan)
    KR = model.K[c] @ model.R[c]
    p = np.cross(x[:, 2], (X - Cb) @ KR.T)
    q = np.cross(x[:, 2], np.broadcast_to(KR @ u, p.shape))
    return np.sum(p * q, axis=1) / base, np.sum(q * q, axis=1)


def baseline_ratio(model, a: int, b: int, c: int) -> float:
    """r = |C_b C_c| / |C_a C_b| in a metric model: where c sits on the line of a collinear triplet."""
    return float(np.linalg.norm(model.C[c] - model.C[b]) / max(np.linalg.norm(model.C[b] - model.C[a]), 1e-300))


def line_scale(result, record: TripletRecord) -> LineScale | None:
    """LineScale of a collinear triplet in its metric model (before BA if metric, else after); None if not placed."""
    if not record.collinear or record.match is None:
        return None
    a, b, c = record.cameras
    for stage, models in (("before BA", result.models_before_ba), ("after BA", result.models)):
        model = next((m for m in models if m.metric and m.C is not None and m.registered[[a, b, c]].all()), None)
        if model is not None:
            break
    else:
        return None
    tracks = result.inputs.tracks
    _, obs = triplet_correspondences(tracks, np.array([[a, b, c]]), max_per_triplet=0)
    xs = np.stack([tracks.xy[obs[:, q]] for q in range(3)], 1)
    num, den = _ratios_along_line(model, a, b, c, xs)
    ok = np.isfinite(num) & (den > 0)
    if not ok.any():
        return None
    q1, med, q3 = np.percentile(num[ok] / den[ok], [25, 50, 75])
    n1, d1 = _ratios_along_line(model, a, b, c, record.match[None])
    return LineScale(float(med), float(0.5 * (q3 - q1)), float(n1[0] / d1[0]), baseline_ratio(model, a, b, c),
                     int(ok.sum()), stage)


def models_without_virtual_cameras(result, cancel=None) -> list:
    """The run's models before BA, had it built no virtual cameras: the same input, cover and settings.

    Averaging and recovery run again (seconds on a few dozen cameras), so
    the caller runs this off the GUI thread; `cancel()` stops it.
    """
    o = result.options
    o = replace(o, solver=replace(o.solver, virtual_cameras="off"))
    averaged = pipeline.run_averaging(result.inputs, result.cover, o, cancel=cancel)
    return pipeline.run_recovery(result.inputs, averaged, o, cancel=cancel)


@dataclass
class VirtualEffect:
    """What the virtual cameras changed for one triplet: its cameras before BA with them and without them.

    The reprojection error covers the observations in the triplet's three
    images. For a metric model also: where c sits on the line (r = |bc| / |ab|),
    and how far the three cameras moved once the two models are aligned on
    all their common cameras (a similarity), centres in units of |ab|.
    """

    reprojection_px: tuple[float, float]  # (with, without)
    ratio: tuple[float, float] | None = None
    centre_shift: float | None = None
    rotation_shift_deg: float | None = None


def _triplet_reprojection(model, cams: np.ndarray) -> float:
    e = model.reprojection_errors()
    t = model.tracks
    seen = np.isin(t.image[model.registered[t.image]], cams)
    return float(np.mean(e[seen])) if seen.any() else float("nan")


def virtual_effect(result, record: TripletRecord, without: list) -> VirtualEffect | None:
    """VirtualEffect of a triplet between the run's models before BA and `without`; None if either lacks it."""
    cams = np.array(record.cameras)
    pick = lambda models: next((m for m in models if m.registered[cams].all()), None)  # noqa: E731
    w, wo = pick(result.models_before_ba), pick(without)
    if w is None or wo is None:
        return None
    effect = VirtualEffect((_triplet_reprojection(w, cams), _triplet_reprojection(wo, cams)))
    if not (w.metric and wo.metric and w.C is not None and wo.C is not None):
        return effect
    a, b, c = cams
    both = np.flatnonzero(w.registered & wo.registered)
    s, A, tau = align_similarity(wo.R[both], wo.C[both], w.R[both], w.C[both])
    moved = np.linalg.norm(s * wo.C[cams] @ A.T + tau - w.C[cams], axis=1)
    turned = rotation_angle_deg(w.R[cams] @ A @ np.swapaxes(wo.R[cams], 1, 2))
    effect.ratio = (baseline_ratio(w, a, b, c), baseline_ratio(wo, a, b, c))
    effect.centre_shift = float(moved.max() / max(np.linalg.norm(w.C[b] - w.C[a]), 1e-300))
    effect.rotation_shift_deg = float(turned.max())
    return effect


def epipole_pixels(e: np.ndarray) -> tuple[np.ndarray, bool]:
    """Pixel position of a homogeneous epipole, and whether it is finite (else its direction at infinity)."""
    w = e[2]
    if abs(w) < 1e-9 * max(np.linalg.norm(e), 1e-300):
        return e[:2] / max(np.linalg.norm(e[:2]), 1e-300), False
    return e[:2] / w, True
