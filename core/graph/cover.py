"""The triplet cover of the viewing graph (paper section 5.2).

Candidates are the triangles of a union of edge-disjoint minimum spanning
trees of the viewing graph (edge weight 1 / inliers). Each triplet gets its
collinearity measures and an error score from a short ADMM on that triplet
alone. Then, by method:

- VC keeps collinear triplets (they get virtual cameras later);
- GPSFM / GESFM drop them, as the reference does;
- R4 uses the consecutive triplets (i-1, i, i+1) of the sequence.

A disconnected cover is joined by shortest paths through the full cover
(all triangles of the viewing graph) instead of keeping only the largest
component, and superfluous triplets are pruned worst first while every
camera stays covered and the triplet graph stays connected.

`TripletCover` records every triplet that was considered, with its measures
and the reason it was kept or dropped, so the GUI can show why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree

from ..averaging.admm import AveragingOptions, average
from ..errors import InputError
from ..methods import METHODS
from ..nview import PairBlocks, hartley_normalisers, normalise_blocks
from ..viewgraph import ViewGraph
from .collinearity import angle_cos, epipole_ratio, pseudo_intrinsics, triplet_epipoles
from .triplet_graph import triplet_adjacency, triplets_in



@dataclass(frozen=True)
class CoverOptions:
    """How the cover is built. Thresholds default to the reference values."""

    # Edge-disjoint spanning trees whose triangles are the candidates. On real KITTI frames
    # (06, 0-9 and 10-29) VC with 3 trees was as accurate after BA as with 5 or 8 and
    # averaged 5-8x faster (fewer virtual cameras); F keeps the reference's 5. On data that did not choose it
    # (`linea benchmark defaults`), 2 or 5 trees moved the default pipeline's error after BA by 0.6 % at most;
    # the paper's chain alone was 2.2 times worse with 2 trees (median) and level with 5 (12 of 21 lower).
    n_trees_f: int = 5
    n_trees_e: int = 3
    epipole_threshold: float = 0.03  # collinear when the epipole ratio is below this
    angle_cos_threshold: float = 0.985  # collinear when max |cos| is at least this (about 10 deg)
    error_iterations: int = 20  # short single-triplet ADMM for the error score
    prune: str = "bad"  # none | bad (drop outlier triplets) | all (a minimal cover)
    # A triplet is an outlier when its error score (the relative change that makes it consistent)
    # exceeds bad_error_factor x the median score of the cover, and max_error absolutely: noisy
    # but sound triplets score near the noise level (1-3 % on House, which chose it), broken ones 10-20 %.
    # Halved or doubled, it moved no error after BA by more than 5.1 % on data that did not choose it
    # (`linea benchmark defaults`).
    bad_error_factor: float = 3.0
    max_error: float = 0.02
    min_inliers: int = 15  # pairs with fewer verified matches take part in no triplet
    # A pair whose tensor disagrees with the others in (the lower quartile of) its triplets is an outlier
    # tensor (a wrong two-view model) and is dropped, when its score exceeds bad_error_factor x
    # the median pair score and this absolute floor. Chosen where sound and wrong tensors part: on
    # synthetic scenes (line, kitti, mixed, random; E and F; 0.5 px; 20 % random tensors; 3 seeds)
    # sound pairs scored at most 0.057 and wrong ones at least 0.12; on the eleven track files 99 %
    # of the measured pairs score below 0.105.
    pair_max_inconsistency: float = 0.1
    full_cover_max_edges: int = 20000  # above this, the full cover is a wider tree union
    sequence_order: bool = True  # images may be a sequence in their given order: add its consecutive triplets


@dataclass
class TripletCover:
    """Every triplet considered, its measures, and whether (and why) it is in the cover."""

    n_images: int
    method: str
    triplets: np.ndarray  # (m, 3) sorted image ids
    source: list[str]  # 'tree union', 'full cover', 'sequence'
    epipole_ratio: np.ndarray  # (m,)
    angle_cos: np.ndarray  # (m,)
    collinear: np.ndarray  # (m,) bool
    error: np.ndarray  # (m,) single-triplet ADMM score (NaN: not in the cover, not scored)
    kept: np.ndarray  # (m,) bool
    reason: list[str]  # why kept or dropped
    candidate_edges: np.ndarray  # (E, 2) the union of spanning trees
    options: CoverOptions = field(default_factory=CoverOptions)
    decision: dict = field(default_factory=dict)  # method auto: what it picked and why
    pair_score: np.ndarray | None = None  # (P,) median inconsistency of the triplets each pair is in
    pair_kept: np.ndarray | None = None  # (P,) False: too weak, or an outlier tensor among its triplets

    @property
    def kept_triplets(self) -> np.ndarray:
        return self.triplets[self.kept]

    def covered_images(self) -> np.ndarray:
        return np.unique(self.kept_triplets) if self.kept.any() else np.zeros(0, int)

    def summary(self) -> dict:
        return {
            "total": int(self.kept.sum()),
            "collinear": int((self.kept & self.collinear).sum()),
            "considered": int(len(self.triplets)),
            "covered_images": int(len(self.covered_images())),
        }


# ---------------------------------------------------------------------------
# graph helpers


def spanning_tree_union(pairs: np.ndarray, weights: np.ndarray, n: int, k: int) -> np.ndarray:
    """Indices of the edges in the union of k edge-disjoint minimum spanning forests."""
    remaining = np.ones(len(pairs), bool)
    chosen = np.zeros(len(pairs), bool)
    lookup = {(int(i), int(j)): p for p, (i, j) in enumerate(pairs)}
    for _ in range(k):
        idx = np.flatnonzero(remaining)
        if len(idx) == 0:
            break
        g = coo_matrix((weights[idx], (pairs[idx, 0], pairs[idx, 1])), shape=(n, n)).tocsr()
        t = minimum_spanning_tree(g).tocoo()
        if t.nnz == 0:
            break
        sel = np.array([lookup[(min(a, b), max(a, b))] for a, b in zip(t.row, t.col)])
        chosen[sel] = True
        remaining[sel] = False
    return np.flatnonzero(chosen)


def triangles(pairs: np.ndarray, n: int) -> np.ndarray:
    """All triangles (i < j < k) of an undirected graph given by its edges (i < j)."""
    if len(pairs) == 0:
        return np.zeros((0, 3), int)
    e = np.unique(np.sort(pairs, axis=1), axis=0)
    order = np.argsort(e[:, 0], kind="stable")
    e = e[order]
    start = np.searchsorted(e[:, 0], np.arange(n + 1))
    # paths i -> j -> k along increasing ids
    cnt = start[e[:, 1] + 1] - start[e[:, 1]]
    first = np.repeat(np.arange(len(e)), cnt)
    off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    second = np.repeat(start[e[:, 1]], cnt) + off
    i, j, k = e[first, 0], e[first, 1], e[second, 1]
    key = e[:, 0].astype(np.int64) * n + e[:, 1]
    skey = np.sort(key)
    q = i.astype(np.int64) * n + k
    pos = np.minimum(np.searchsorted(skey, q), len(skey) - 1)
    ok = skey[pos] == q
    return np.stack([i[ok], j[ok], k[ok]], axis=1)


def _masked(adj, mask: np.ndarray):
    """The adjacency restricted to the triplets in `mask` (others keep no edge).

    Zeroed entries are dropped: scipy's graph routines count a stored zero as an edge.
    """
    m = adj.multiply(mask[:, None]).multiply(mask[None, :]).tocsr()
    m.eliminate_zeros()
    return m


def _triplet_graph(triplets: np.ndarray, n: int):
    """Symmetric adjacency of the triplet graph (triplets sharing a pair), as CSR."""
    m = len(triplets)
    u, v = triplet_adjacency(triplets, n)
    return coo_matrix((np.ones(2 * len(u)), (np.r_[u, v], np.r_[v, u])), shape=(m, m)).tocsr()


# ---------------------------------------------------------------------------
# measures


def measure_triplets(graph: ViewGraph, triplets: np.ndarray, options: CoverOptions):
    """Collinearity measures and collinear flag of sorted triplets of real images."""
    B = PairBlocks(graph.n_images, graph.pairs, graph.F)
    tp = B.triplet_pair_index(triplets)
    e = triplet_epipoles(graph.F, tp)
    pp = graph.principal_points[triplets]
    ratio = epipole_ratio(e, pp)
    K = graph.K if graph.K is not None else pseudo_intrinsics(graph.sizes, graph.principal_points)
    cos = angle_cos(e, np.linalg.inv(K)[triplets])
    collinear = (cos >= options.angle_cos_threshold)
    if not graph.calibrated:
        collinear |= ratio < options.epipole_threshold
    return ratio, cos, collinear


PAIR_QUANTILE = 0.25  # a pair is judged by the consistency of the best quarter of its triangles


def screen_pairs(blocks: PairBlocks, kept: np.ndarray, n: int, options: CoverOptions) -> tuple[np.ndarray, np.ndarray]:
    """Drop outlier tensors: pairs whose triangles are inconsistent. Returns (kept, score) per pair.

    A dropped pair's score is the one it had when it was dropped.

    A triangle's inconsistency is how far its three tensors are from being
    realised by cameras (`triplet_realisability`), zero for any consistent
    triplet, collinear ones included. A wrong tensor spoils every triangle
    it is in, while a good one sits in consistent triangles with other good
    ones. A pair's score is the lower quartile of its triangles' scores
    (NaN: fewer than 2): with a fraction f of wrong tensors a good pair
    keeps (1 - f)^2 of its triangles clean, more than a quarter up to
    f = 0.5, where a median fails from f = 0.3 on (and did, for good pairs
    in a corner of the graph with many wrong ones, at f = 0.2). Pairs go
    worst first, and the scores are taken again over the triangles left, so
    that once the worst tensors are gone their neighbours' scores clear up.
    A pair over the limit is dropped only while its images keep more than
    two pairs: their tensors are all such images have. The degrees are
    those at the start of a round, so an image with three pairs can lose two
    at once. That is kept on purpose: the Sceaux castle's last image lost its
    pairs of 16 and 21 matches so, and keeping the better of them, as a guard
    per drop would, placed that camera 14 degrees and 1.2 spacings from
    where GLOMAP and Linea with COLMAP's SIFT put it (1.3 degrees apart).
    """
    from ..nview import triplet_realisability

    kept = kept.copy()
    score = np.full(len(blocks.pairs), np.nan)
    live_pairs = np.flatnonzero(kept)
    sub = blocks.pairs[live_pairs]
    if len(live_pairs) > options.full_cover_max_edges:
        sub = sub[spanning_tree_union(sub, np.ones(len(sub)), n, 3 * max(options.n_trees_e, options.n_trees_f))]
    tri = triangles(sub, n)
    if len(tri) == 0:
        return kept, score
    tp = blocks.triplet_pair_index(tri)
    c = triplet_realisability(blocks.triplet_matrices(tri))
    dropped_at = np.full(len(blocks.pairs), np.nan)  # a dropped pair keeps the score that dropped it
    for _ in range(50):
        whole = np.all(kept[tp], axis=1)
        score = _lower_quartiles(tp[whole], c[whole], len(blocks.pairs))
        live = kept & np.isfinite(score)
        if not live.any():
            break
        limit = max(options.pair_max_inconsistency, options.bad_error_factor * float(np.median(score[live])))
        degree = np.bincount(blocks.pairs[kept].ravel(), minlength=n)
        over = live & (score > limit) & (degree[blocks.pairs[:, 0]] > 2) & (degree[blocks.pairs[:, 1]] > 2)
        if not over.any():
            break
        drop = over & (score >= 0.5 * score[over].max())
        dropped_at[drop] = score[drop]
        kept &= ~drop
    return kept, np.where(np.isnan(dropped_at), score, dropped_at)


def _lower_quartiles(tp: np.ndarray, c: np.ndarray, n_pairs: int) -> np.ndarray:
    """Per pair, the PAIR_QUANTILE quantile (interpolated) of the scores c of its triangles tp; NaN below 2."""
    p, v = tp.ravel(), np.repeat(c, 3)
    order = np.lexsort((v, p))
    p, v = p[order], v[order]
    ids, start, count = np.unique(p, return_index=True, return_counts=True)
    pos = PAIR_QUANTILE * (count - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, count - 1)
    q = v[start + lo] + (pos - lo) * (v[start + hi] - v[start + lo])
    out = np.full(n_pairs, np.nan)
    ok = count >= 2
    out[ids[ok]] = q[ok]
    return out


def triplet_errors(blocks: PairBlocks, triplets: np.ndarray, method: str, iterations: int) -> np.ndarray:
    """Error score of each triplet alone: how far its tensors are from a consistent triplet.

    A short ADMM on each triplet by itself, with a unit data weight so that
    it nears the projection of the measured triplet onto the constraint set
    within a few iterations; the score is the relative distance between the
    measured and the consistent triplet.
    """
    m = len(triplets)
    if m == 0:
        return np.zeros(0)
    tp = blocks.triplet_pair_index(triplets)
    k = np.arange(m)
    pairs = np.concatenate([np.stack([3 * k, 3 * k + 1], 1), np.stack([3 * k, 3 * k + 2], 1), np.stack([3 * k + 1, 3 * k + 2], 1)])
    own = PairBlocks(3 * m, pairs, np.concatenate([blocks.blocks[tp[:, 0]], blocks.blocks[tp[:, 1]], blocks.blocks[tp[:, 2]]]))
    local = np.stack([3 * k, 3 * k + 1, 3 * k + 2], 1)
    # the spectral sets only: a triplet alone gives no scale to eq. 8's block norms
    res = average(own, local, method, AveragingOptions(data_weight=1.0, max_iterations=iterations, tolerance=0.0,
                                                       adaptive_rho=False, essential_constraints="spectral"))
    return res.triplet_distance


# ---------------------------------------------------------------------------
# cover construction


def _connect(kept: np.ndarray, allowed: np.ndarray, adj, triplets: np.ndarray, n: int, reason: list[str],
             cost: np.ndarray | None = None) -> np.ndarray:
    """Join the kept triplets' components (and uncovered cameras) by shortest paths through `allowed`.

    One multi-source shortest-path search from all kept triplets (entering a
    triplet costs `cost`, default 1: paths in hops) gives every allowed
    triplet its nearest kept one. The components are joined along the
    bridges of a minimum spanning tree over them (Mehlhorn's Steiner tree
    heuristic), then each camera nothing covers yet along its cheapest path.
    One search in all, where a search per join was quadratic in the number
    of components. Components that no path reaches stay apart: they become
    separate models.
    """
    kept = kept.copy()
    if not kept.any():
        return kept
    allowed = allowed | kept
    sub = _masked(adj, allowed)
    if cost is not None:
        sub = sub.tocoo()
        sub = coo_matrix((0.5 * (cost[sub.row] + cost[sub.col]), (sub.row, sub.col)), shape=sub.shape).tocsr()
    dist, pred, source = dijkstra(sub, directed=False, indices=np.flatnonzero(kept), unweighted=cost is None,
                                  min_only=True, return_predecessors=True)
    n_comp, comp = connected_components(_masked(adj, kept), directed=False)
    region = np.where(source >= 0, comp[np.maximum(source, 0)], -1).astype(np.int64)
    covered = np.zeros(n, bool)
    covered[triplets[kept].ravel()] = True

    def keep_path(v):
        while v >= 0 and not kept[v]:
            kept[v] = covered[triplets[v]] = True
            reason[v] = "kept: joins the cover (shortest path through the full cover)"
            v = pred[v]

    # bridges: an edge between two regions closes a path between their components
    e = sub.tocoo()
    u, v, w = e.row, e.col, np.ones(e.nnz) if cost is None else e.data
    cross = (u < v) & (region[u] >= 0) & (region[v] >= 0) & (region[u] != region[v])
    u, v, length = u[cross], v[cross], (dist[u] + w + dist[v])[cross]
    a, b = np.minimum(region[u], region[v]), np.maximum(region[u], region[v])
    key = a * n_comp + b
    order = np.lexsort((length, key))
    cheapest = order[np.unique(key[order], return_index=True)[1]]  # the cheapest bridge per pair of components
    tree = minimum_spanning_tree(coo_matrix((length[cheapest], (a[cheapest], b[cheapest])),
                                            shape=(n_comp, n_comp))).tocoo()
    tree_key = np.minimum(tree.row, tree.col).astype(np.int64) * n_comp + np.maximum(tree.row, tree.col)
    for k in cheapest[np.isin(key[cheapest], tree_key)]:
        keep_path(u[k])
        keep_path(v[k])
    # cameras nothing covers yet, each along the cheapest path to a triplet that covers it
    cam, tri = triplets.ravel(), np.repeat(np.arange(len(triplets)), 3)
    reach = np.isfinite(dist[tri])
    cam, tri = cam[reach], tri[reach]
    by_camera = np.lexsort((dist[tri], cam))
    cams, nearest = np.unique(cam[by_camera], return_index=True)
    best = tri[by_camera][nearest]
    nearest_first = np.argsort(dist[best], kind="stable")
    for c, t in zip(cams[nearest_first], best[nearest_first]):
        if not covered[c]:
            keep_path(t)
    return kept


def _prune(kept: np.ndarray, order: np.ndarray, triplets: np.ndarray, n: int, adj) -> np.ndarray:
    """Drop the triplets in `order` (worst first) whose removal keeps coverage and connectivity.

    Passes repeat until nothing more can go: a triplet that joins another one
    to the cover becomes removable once that other one is removed.
    """
    kept = kept.copy()
    cover_count = np.bincount(triplets[kept].ravel(), minlength=n)
    adj = adj.tocsr()
    changed = True
    while changed:
        changed = False
        for v in order:
            if not kept[v]:
                continue
            cams = triplets[v]
            if np.any(cover_count[cams] <= 1):
                continue
            nb = adj.indices[adj.indptr[v]:adj.indptr[v + 1]]
            nb = nb[kept[nb]]
            if len(nb) == 0:
                continue
            kept[v] = False
            if not _still_connected(kept, nb, adj):
                kept[v] = True
                continue
            cover_count[cams] -= 1
            changed = True
    return kept


def _still_connected(kept: np.ndarray, nb: np.ndarray, adj) -> bool:
    """Whether the kept neighbours `nb` of a removed triplet still reach each other."""
    if len(nb) <= 1:
        return True
    sub = adj[nb][:, nb]
    if connected_components(sub, directed=False)[0] == 1:  # fast local check
        return True
    k_adj = _masked(adj, kept)
    _, lab = connected_components(k_adj, directed=False)
    return len(np.unique(lab[nb])) == 1


def build_cover(graph: ViewGraph, method: str, options: CoverOptions = CoverOptions(), progress=None) -> TripletCover:
    """The triplet cover for `method` (vc, r4, gpsfm or gesfm); see the module docstring."""
    m = METHODS.get(method)
    if m is None:
        raise ValueError(f"unknown method {method!r}")
    if m.needs_calibration and not graph.calibrated:
        raise InputError(f"{method} averages essential matrices and needs calibrated images")
    n = graph.n_images
    calibrated = m.on_essentials(graph.calibrated)
    if calibrated:
        blocks = PairBlocks(n, graph.pairs, graph.E).unit_frobenius()
    else:  # pixel F blocks are badly scaled: score them in Hartley-normalised coordinates
        blocks = normalise_blocks(PairBlocks(n, graph.pairs, graph.F), hartley_normalisers(graph.keypoints, graph.sizes))
    pair_kept = graph.n_inliers >= options.min_inliers  # a weak pair's tensor is unreliable
    pair_kept, pair_score = screen_pairs(blocks, pair_kept, n, options)
    strong = np.flatnonzero(pair_kept)
    pairs = graph.pairs[strong]
    w = 1.0 / np.maximum(graph.n_inliers[strong], 1)
    k = options.n_trees_e if calibrated else options.n_trees_f
    cand_edges = strong[spanning_tree_union(pairs, w, n, k)]
    cand = triangles(graph.pairs[cand_edges], n)
    if len(pairs) > options.full_cover_max_edges:
        full = triangles(pairs[spanning_tree_union(pairs, w, n, 3 * k)], n)
    else:
        full = triangles(pairs, n)
    # Consecutive triplets (i-1, i, i+1), where the graph has them: R4's cover, and candidates
    # for every method. The tree union prefers pairs with many matches, which in a video need
    # not be near ones (a triplet (0, 1, 16) fixes camera 16 through a 1:16 baseline ratio).
    seq = np.zeros((0, 3), int)
    if options.sequence_order and n >= 3:
        seq = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
        pb = PairBlocks(n, pairs, np.zeros((len(pairs), 3, 3)))
        seq = seq[(pb.index(seq[:, 0], seq[:, 1]) >= 0) & (pb.index(seq[:, 0], seq[:, 2]) >= 0) & (pb.index(seq[:, 1], seq[:, 2]) >= 0)]
    allt = np.unique(np.concatenate([seq, cand, full]), axis=0) if (len(cand) + len(full) + len(seq)) else np.zeros((0, 3), int)
    if len(allt) == 0:
        return _empty(graph, method, options, graph.pairs[cand_edges])

    in_seq, in_cand = triplets_in(allt, seq, n), triplets_in(allt, cand, n)
    source = ["sequence" if s else "tree union" if c else "full cover" for s, c in zip(in_seq, in_cand)]
    if progress:
        progress(0.2, f"{len(cand)} candidate triplets, {len(allt)} in the full cover")
    ratio, cos, collinear = measure_triplets(graph, allt, options)
    if m.epipoles_decide:  # the reference: the epipole ratio alone decides for fundamental matrices
        collinear = ratio < options.epipole_threshold
    avg_method = m.averaging(calibrated)
    adj = _triplet_graph(allt, n)
    reason = ["dropped: not needed" for _ in range(len(allt))]
    if m.rank4:
        kept = in_seq.copy()
        for v in np.flatnonzero(kept):
            reason[v] = "kept: consecutive triplet of the sequence"
        allowed = np.ones(len(allt), bool)
    else:
        kept = in_cand | in_seq
        allowed = np.ones(len(allt), bool)
        if m.drops_collinear:
            for v in np.flatnonzero(collinear):
                reason[v] = "dropped: collinear (the reference filters collinear triplets)"
            kept &= ~collinear
            allowed = ~collinear
        for v in np.flatnonzero(kept):
            reason[v] = ("kept: candidate (triangle of the spanning-tree union)" if in_cand[v]
                         else "kept: consecutive triplet of the sequence")
    # in a sequence, joining through a wide triplet such as (0, 11, 16) fixes its cameras through
    # extreme baseline ratios: paths prefer triplets of nearby images
    span_cost = (1.0 + (allt[:, 2] - allt[:, 0] - 2)) if options.sequence_order else None
    kept = _connect(kept, allowed, adj, allt, n, reason, span_cost)
    if m.drops_collinear and kept.any():
        k_adj = _masked(adj, kept)
        _, lab = connected_components(k_adj, directed=False)
        main = np.bincount(lab[kept]).argmax()
        for v in np.flatnonzero(kept & (lab != main)):
            reason[v] = "dropped: outside the largest connected component"
        kept &= lab == main
    # error scores for the cover's triplets only: the full cover can be far larger
    if progress:
        progress(0.5, "triplet error scores")
    error = np.full(len(allt), np.nan)
    error[kept] = triplet_errors(blocks, allt[kept], avg_method, options.error_iterations)
    if options.prune != "none" and not m.rank4:
        order = np.flatnonzero(kept)[np.argsort(-error[kept])]
        if options.prune == "bad":
            limit = max(options.max_error, options.bad_error_factor * float(np.median(error[kept])) if kept.any() else 0.0)
            order = order[error[order] > limit]
            why = f"pruned: error {{:.3f}} above {limit:.3f} ({options.bad_error_factor:g} x the median)"
        else:
            why = "pruned: superfluous (error {:.3f})"
        kept2 = _prune(kept, order, allt, n, adj)
        for v in np.flatnonzero(kept & ~kept2):
            reason[v] = why.format(error[v])
        kept = kept2
    return TripletCover(n, method, allt, source, ratio, cos, collinear, error, kept, reason,
                        graph.pairs[cand_edges], options, pair_score=pair_score, pair_kept=pair_kept)


def _empty(graph, method, options, edges) -> TripletCover:
    z = np.zeros(0)
    return TripletCover(graph.n_images, method, np.zeros((0, 3), int), [], z, z, z.astype(bool), z,
                        z.astype(bool), [], edges, options)
