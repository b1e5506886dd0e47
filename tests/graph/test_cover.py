"""Triplet cover: candidates, collinearity measures, enrichment and pruning."""

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.graph.collinearity import angle_cos, epipole_ratio, triplet_epipoles
from core.graph.cover import _connect, _prune, _triplet_graph, build_cover, spanning_tree_union, triangles
from core.nview import PairBlocks
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def test_spanning_trees_are_edge_disjoint_and_span(rng):
    n = 12
    pairs = np.array(list(itertools.combinations(range(n), 2)))
    w = rng.random(len(pairs))
    chosen = spanning_tree_union(pairs, w, n, 3)
    assert len(chosen) == len(set(chosen.tolist())) == 3 * (n - 1)
    # the first tree is the minimum spanning tree of the whole graph
    one = spanning_tree_union(pairs, w, n, 1)
    g = coo_matrix((np.ones(len(one)), (pairs[one, 0], pairs[one, 1])), shape=(n, n))
    assert connected_components(g, directed=False)[0] == 1


@given(st.integers(4, 14), st.floats(0.2, 0.9), st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_triangles_match_brute_force(n, density, seed):
    rng = np.random.default_rng(seed)
    pairs = np.array([p for p in itertools.combinations(range(n), 2) if rng.random() < density]).reshape(-1, 2)
    edges = {tuple(p) for p in pairs.tolist()}
    brute = {t for t in itertools.combinations(range(n), 3)
             if {(t[0], t[1]), (t[0], t[2]), (t[1], t[2])} <= edges}
    assert {tuple(t) for t in triangles(pairs, n).tolist()} == brute


def _measures(layout, pp_shift=(0.0, 0.0)):
    s = make_scene(SceneOptions(layout=layout, n_cameras=3, n_points=400))
    s.K[:, :2, 2] += pp_shift
    g = measure(s, MeasureOptions(exact=True, calibrated=True))
    tp = PairBlocks(3, g.pairs, g.F).triplet_pair_index(np.array([[0, 1, 2]]))
    e = triplet_epipoles(g.F, tp)
    return e, g


def test_collinearity_measures_separate_lines_from_general_position():
    e_line, g_line = _measures("line")
    e_gen, g_gen = _measures("random")
    for e, g, collinear in ((e_line, g_line, True), (e_gen, g_gen, False)):
        pp = g.principal_points[None, [0, 1, 2]]
        cos = angle_cos(e, np.linalg.inv(g.K)[None, [0, 1, 2]])[0]
        ratio = epipole_ratio(e, pp)[0]
        assert (cos > 0.999999) == collinear
        assert (ratio < 1e-6) == collinear


def test_epipole_ratio_uses_each_images_own_principal_point():
    e, g = _measures("random", pp_shift=(150.0, -80.0))
    own = epipole_ratio(e, g.principal_points[None, [0, 1, 2]])[0]
    centre = epipole_ratio(e, (g.sizes / 2.0)[None, [0, 1, 2]])[0]
    assert not np.isclose(own, centre, rtol=1e-3)
    # build_cover reports the measure with the image's own principal point
    s = make_scene(SceneOptions(layout="random", n_cameras=5, n_points=300))
    s.K[:, :2, 2] += (150.0, -80.0)
    gg = measure(s, MeasureOptions(exact=True, calibrated=True))
    c = build_cover(gg, "vc")
    tp = PairBlocks(5, gg.pairs, gg.F).triplet_pair_index(c.triplets)
    expect = epipole_ratio(triplet_epipoles(gg.F, tp), gg.principal_points[c.triplets])
    assert np.allclose(c.epipole_ratio, expect)


def test_cover_records_every_triplet_with_a_reason():
    s = make_scene(SceneOptions(layout="mixed", n_cameras=12, n_points=1200))
    g = measure(s, MeasureOptions(exact=True, calibrated=True))
    c = build_cover(g, "gesfm")
    assert len(c.reason) == len(c.triplets) == len(c.collinear) == len(c.source)
    assert all(r.startswith(("kept", "dropped", "pruned")) for r in c.reason)
    assert all(c.reason[k].startswith("kept") for k in np.flatnonzero(c.kept))
    assert np.all(~c.collinear[c.kept])  # the reference cover keeps no collinear triplet
    assert any("collinear" in c.reason[k] for k in np.flatnonzero(c.collinear))
    assert np.all(np.isfinite(c.error[c.kept]))


def random_triplet_world(rng, n):
    """A random connected viewing graph and its full cover."""
    pairs = [(i, i + 1) for i in range(n - 1)] + [p for p in itertools.combinations(range(n), 2) if rng.random() < 0.35]
    pairs = np.unique(np.array(pairs), axis=0)
    tri = triangles(pairs, n)
    return pairs, tri


def _connected_and_covering(kept, tri, n):
    adj = _triplet_graph(tri, n)
    k = np.flatnonzero(kept)
    sub = adj[k][:, k]
    one = connected_components(sub, directed=False)[0] == 1
    return one, set(np.unique(tri[kept]).tolist())


@given(st.integers(6, 16), st.integers(0, 100_000))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_pruning_keeps_coverage_and_connectivity(n, seed):
    rng = np.random.default_rng(seed)
    pairs, tri = random_triplet_world(rng, n)
    if len(tri) == 0:
        return
    adj = _triplet_graph(tri, n)
    kept = np.ones(len(tri), bool)
    _, lab = connected_components(adj, directed=False)
    kept = lab == np.bincount(lab).argmax()  # one connected component to start from
    before_one, before_cams = _connected_and_covering(kept, tri, n)
    assert before_one
    order = rng.permutation(len(tri))  # any order: "worst first" is just one of them
    pruned = _prune(kept, order, tri, n, adj)
    one, cams = _connected_and_covering(pruned, tri, n)
    assert one and cams == before_cams
    assert pruned.sum() <= kept.sum()
    # minimal: no remaining triplet can be removed without breaking a property
    for v in np.flatnonzero(pruned):
        trial = pruned.copy()
        trial[v] = False
        if trial.sum() == 0:
            continue
        ok, c2 = _connected_and_covering(trial, tri, n)
        assert not (ok and c2 == cams)


@given(st.integers(8, 16), st.integers(0, 100_000))
@settings(max_examples=40, deadline=None)
def test_enrichment_joins_components_through_the_full_cover(n, seed):
    rng = np.random.default_rng(seed)
    pairs, tri = random_triplet_world(rng, n)
    if len(tri) < 4:
        return
    adj = _triplet_graph(tri, n)
    _, lab = connected_components(adj, directed=False)
    main = lab == np.bincount(lab).argmax()
    start = np.zeros(len(tri), bool)
    members = np.flatnonzero(main)
    start[rng.choice(members, size=min(3, len(members)), replace=False)] = True  # scattered pieces
    reason = [""] * len(tri)
    joined = _connect(start, np.ones(len(tri), bool), adj, tri, n, reason)
    one, cams = _connected_and_covering(joined, tri, n)
    assert one
    assert cams == set(np.unique(tri[main]).tolist())  # every camera the full cover reaches
    assert all(reason[v].startswith("kept: joins") for v in np.flatnonzero(joined & ~start))
