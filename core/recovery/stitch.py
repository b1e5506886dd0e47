"""Stitching triplet reconstructions into one frame.

Two triplets are adjacent in the triplet graph when they share two cameras.
The graph is walked breadth first from its centre (found by a double BFS
sweep), so that the tree is as shallow as possible: every hop adds a little
error, and an arbitrary spanning tree of a sequence can be many times deeper
(44 hops against 8 for 20 KITTI-like cameras). Among the possible parents one
level up, each triplet takes the best-recovered one. Each tree edge gives the
transform from the child's frame to the parent's, from the two shared
cameras: a 4x4 projective H (a small
homogeneous linear system with the two camera scales), or a similarity
whose rotation comes from both shared cameras and whose scale and
translation are fitted by least squares on both centres.

Transforms are 4x4 matrices in both cases, so all of them are computed in
one batch and composed towards the root by pointer jumping (log depth
batched products), not by a Python walk over the triplets. Every triplet that holds a camera then gives an estimate of it in the common
frame; the camera takes the mean of the estimates that agree with their
median, so that one badly recovered triplet cannot misplace it.

Euclidean components are then solved jointly: first the scale of every
triplet from all the baselines that triplets share (log-linear least
squares), then all centres with those scales fixed. Solving scales and
centres in one least-squares problem would be biased: a triplet's residual
shrinks with its scale, so the solution shrinks away from the root.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, diags
from scipy.sparse.csgraph import connected_components, shortest_path
from scipy.sparse.linalg import splu

from ..geometry import project_to_so3
from ..graph.triplet_graph import triplet_adjacency

NO_MATCHES_PENALTY = 1.0  # triplet qualities at or above this come from tensors alone (see recovery.triplets)


@dataclass
class Stitched:
    """One connected component of stitched triplets."""

    cameras: np.ndarray  # (k,) image ids placed
    P: np.ndarray | None  # (k, 3, 4) projective cameras (normalised coordinates)
    R: np.ndarray | None  # (k, 3, 3) Euclidean
    C: np.ndarray | None  # (k, 3)
    triplets: np.ndarray  # (t,) indices of the triplets used
    depth: np.ndarray  # (t,) depth of each triplet in the tree


def _bfs_tree(triplets: np.ndarray, quality: np.ndarray, n: int):
    """Shallowest spanning forest: per component, BFS from a centre; parents chosen by quality.

    Returns parent (m,) (roots point to themselves), depth (m,) and the
    component label of each triplet.
    """
    m = len(triplets)
    u, v = triplet_adjacency(triplets, n)
    g = coo_matrix((np.ones(len(u)), (u, v)), shape=(m, m)).tocsr()
    g = g + g.T
    _, labels = connected_components(g, directed=False)
    depth = np.full(m, -1)
    for lab in np.unique(labels):
        members = np.flatnonzero(labels == lab)
        start = members[np.argmin(quality[members])]
        # double sweep: the middle of a longest shortest path approximates the centre
        d0 = _hops(g, start)
        far = members[np.argmax(d0[members])]
        d1 = _hops(g, far)
        far2 = members[np.argmax(d1[members])]
        d2 = _hops(g, far2)
        ecc = np.maximum(d1, d2)[members]
        root = members[np.lexsort((quality[members], ecc))[0]]
        depth[members] = _hops(g, root)[members]
    # each node's parent: the best-quality neighbour one level up
    uu = np.concatenate([u, v])
    vv = np.concatenate([v, u])
    up = depth[uu] == depth[vv] - 1
    uu, vv = uu[up], vv[up]
    order = np.lexsort((quality[uu], vv))
    uu, vv = uu[order], vv[order]
    parent = np.arange(m)
    if len(vv):
        first = np.r_[True, vv[1:] != vv[:-1]]
        parent[vv[first]] = uu[first]
    return parent, depth, labels


def _hops(g, source: int) -> np.ndarray:
    """Hop distance from `source` to every triplet (-1 where unreachable)."""
    d = shortest_path(g, directed=False, unweighted=True, indices=source)
    return np.where(np.isfinite(d), d, -1).astype(int)


def _shared(tri_child: np.ndarray, tri_parent: np.ndarray):
    """Positions (in child and in parent) of the two cameras each tree edge shares."""
    eq = tri_child[:, :, None] == tri_parent[:, None, :]  # (e, 3, 3)
    pos_c = np.argsort(~eq.any(axis=2), axis=1, kind="stable")[:, :2]
    pos_p = np.argmax(np.take_along_axis(eq, pos_c[:, :, None], axis=1), axis=2)
    return pos_c, pos_p


def _projective_edge(Pc: np.ndarray, Pp: np.ndarray) -> np.ndarray:
    """G (e, 4, 4) with P_child ~ P_parent G for the two shared cameras of each edge."""
    e = len(Pc)
    A = np.zeros((e, 24, 18))
    for s in range(2):
        Pp_s = Pp[:, s] / np.linalg.norm(Pp[:, s], axis=(1, 2), keepdims=True)
        Pc_s = Pc[:, s] / np.linalg.norm(Pc[:, s], axis=(1, 2), keepdims=True)
        A[:, 12 * s:12 * s + 12, :16] = -np.einsum("eac,bd->eabcd", Pp_s, np.eye(4)).reshape(e, 12, 16)
        A[:, 12 * s:12 * s + 12, 16 + s] = Pc_s.reshape(e, 12)
    _, _, vt = np.linalg.svd(A)
    G = vt[:, -1, :16].reshape(e, 4, 4)
    return G / np.linalg.norm(G, axis=(1, 2), keepdims=True)


def _similarity_edge(Rc, Cc, Rp, Cp) -> np.ndarray:
    """S (e, 4, 4) = [[sR, tau], [0, 1]] mapping child-frame points to the parent frame."""
    R = project_to_so3(np.einsum("esji,esjk->eik", Rp, Rc))  # sum_s R_p^T R_c
    mc, mp = Cc.mean(axis=1), Cp.mean(axis=1)
    dc = np.einsum("eij,esj->esi", R, Cc - mc[:, None])
    dp = Cp - mp[:, None]
    s = np.sum(dc * dp, axis=(1, 2)) / np.maximum(np.sum(dc * dc, axis=(1, 2)), 1e-300)
    S = np.zeros((len(R), 4, 4))
    S[:, :3, :3] = s[:, None, None] * R
    S[:, :3, 3] = mp - s[:, None] * np.einsum("eij,ej->ei", R, mc)
    S[:, 3, 3] = 1.0
    return S


def _group_sum(groups: np.ndarray, values: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Sum of values (k, ...) per group, for the sorted unique group ids `ids`."""
    pos = np.searchsorted(ids, groups)
    out = np.zeros((len(ids),) + values.shape[1:])
    np.add.at(out, pos, values)
    return out


def group_median(groups: np.ndarray, values: np.ndarray, ids: np.ndarray, lower: bool = False) -> np.ndarray:
    """Per-group median of each column of values (k, d); with `lower`, the lower middle value of an even count."""
    pos = np.searchsorted(ids, groups)
    count = np.bincount(pos, minlength=len(ids))
    start = np.r_[0, np.cumsum(count)[:-1]]
    med = np.zeros((len(ids), values.shape[1]))
    for j in range(values.shape[1]):  # a loop over coordinates, not over cameras
        v = values[np.lexsort((values[:, j], pos)), j]
        med[:, j] = v[start + (count - 1) // 2] if lower else 0.5 * (v[start + (count - 1) // 2] + v[start + count // 2])
    return med


def _consensus_weights(groups: np.ndarray, values: np.ndarray, quality: np.ndarray, verified: np.ndarray):
    """Which estimates of each camera to average.

    Every triplet that holds a camera gives an estimate of it in the common
    frame; taking the first one (as a plain breadth-first walk would) lets a
    single badly recovered triplet misplace its camera. Estimates from
    triplets whose scale rests on 3-view matches (`verified`) outvote the
    others. With three or more, those within 3 robust sigmas of the
    per-camera median are averaged; with fewer, the best-quality one is kept.
    """
    ids = np.unique(groups)
    pos = np.searchsorted(ids, groups)
    has_verified = np.zeros(len(ids), bool)
    np.logical_or.at(has_verified, pos, verified)
    use = verified | ~has_verified[pos]
    g, v = groups[use], values[use]
    count = np.bincount(pos[use], minlength=len(ids))
    med = group_median(g, v, ids)
    r = np.linalg.norm(v - med[np.searchsorted(ids, g)], axis=1)
    sigma = 1.4826 * group_median(g, r[:, None], ids)[:, 0]
    limit = np.maximum(3.0 * sigma, 1e-12 * np.maximum(np.linalg.norm(med, axis=1), 1e-300))
    w = np.zeros(len(groups))
    w[use] = (r <= limit[np.searchsorted(ids, g)]).astype(float)
    # cameras with one or two usable estimates: the best-quality one alone
    few = count[pos] < 3
    qq = np.where(use, quality, np.inf)
    order = np.lexsort((qq, pos))
    best = order[np.r_[True, pos[order][1:] != pos[order][:-1]]]
    w[few] = 0.0
    w[best[few[best]]] = 1.0
    return ids, w


def _scale_averaging(tri: np.ndarray, local: np.ndarray, log_s0: np.ndarray, verified: np.ndarray,
                     root: int, n: int, rounds: int = 5) -> np.ndarray:
    """The log scale of every triplet's frame, from every baseline that two triplets share.

    Two triplets that share two cameras see one baseline, so their scales
    differ by the ratio of its local lengths: log s_t - log s_u = log l_u - log l_t.
    Solving over all shared baselines at once (not only the tree's), with the
    root fixed and Cauchy reweighting, averages the ratios' noise instead of
    multiplying it along the tree's paths. The residual is a log, so no scale
    is favoured over another.
    """
    u, v = triplet_adjacency(tri, n)
    pos_u, pos_v = _shared(tri[u], tri[v])
    rows = np.arange(len(u))[:, None]
    l_u = np.linalg.norm(np.diff(local[u][rows, pos_u], axis=1)[:, 0], axis=1)
    l_v = np.linalg.norm(np.diff(local[v][rows, pos_v], axis=1)[:, 0], axis=1)
    ok = (l_u > 0) & (l_v > 0) & np.isfinite(l_u * l_v)
    u, v = u[ok], v[ok]
    obs = np.log(l_v[ok]) - np.log(l_u[ok])  # log s_u - log s_v
    # a ratio that rests on tensors alone (no 3-view matches) still bridges, but is outvoted
    prior = np.where(verified[u] & verified[v], 1.0, 0.05)
    w = prior
    m, e = len(tri), len(u)
    if m == 1 or e == 0:
        return log_s0
    A = coo_matrix((np.r_[np.ones(e), -np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[u, v])),
                   shape=(e, m)).tocsc()
    free = np.flatnonzero(np.arange(m) != root)
    b = obs - A[:, [root]].toarray()[:, 0] * log_s0[root]
    A = A[:, free]
    x = log_s0[free]
    for _ in range(rounds):
        N = (A.T @ diags(w) @ A).tocsc()
        # a faint pull to the tree's value keeps a triplet that lost its only ratio in place
        eps = 1e-9 * max(float(N.diagonal().max()), 1e-300)
        x = splu(N + diags(np.full(len(free), eps))).solve(A.T @ (w * b) + eps * log_s0[free])
        r = np.abs(A @ x - b)
        sigma = max(1.4826 * float(np.median(r)), 1e-12)
        w = prior / (1.0 + (r / (3.0 * sigma)) ** 2)
    out = log_s0.copy()
    out[free] = x
    return out


def _joint_centres(cams, ids, Rot, shift, local, scale, init, weights, tri_of, root, rounds: int = 3):
    """All camera centres at once, by least squares over every triplet (Euclidean).

    Each triplet t maps its local centres c into the common frame with its
    scale s_t (from _scale_averaging, held fixed here), its rotation Q_t (from
    the tree, or fitted to better rotations) and its own shift u_t: C_i = s_t Q_t c_tk + u_t. Solving for every C_i
    and u_t together, with the root triplet fixed, spreads the error over all
    triplets instead of accumulating it along the tree's paths. Residuals are
    divided by s_t, so each triplet counts in its own units, and Cauchy
    reweighting keeps a bad triplet from pulling its cameras. The scales must
    not be free here: with them free, every triplet's residual shrinks with its
    scale, and the solution shrinks away from the root (measured: a 200-camera
    sequence whose step lengths drifted by a factor of 4000).
    """
    trip, tpos = np.unique(tri_of, return_inverse=True)
    m, n_c, k = len(trip), len(ids), len(cams)
    ci = np.searchsorted(ids, cams)
    q = scale[:, None] * np.einsum("kij,kj->ki", Rot, local)  # s_t Q_t c_tk
    r_pos = int(np.searchsorted(trip, root))
    free = np.arange(m) != r_pos
    col_of = -np.ones(m, int)
    col_of[free] = np.arange(int(free.sum()))
    fr = free[tpos]
    rows, cols, vals = [], [], []
    for d in range(3):
        r = 3 * np.arange(k) + d
        rows += [r, r[fr]]
        cols += [3 * ci + d, 3 * n_c + 3 * col_of[tpos[fr]] + d]
        vals += [np.ones(k), -np.ones(int(fr.sum()))]
    A = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(3 * k, 3 * n_c + 3 * int(free.sum()))).tocsr()
    root_shift = shift[np.flatnonzero(~fr)[0]] if (~fr).any() else np.zeros(3)
    b = (q + np.where(fr[:, None], 0.0, root_shift)).ravel()
    u0 = np.zeros((m, 3))
    u0[tpos] = shift
    x = np.concatenate([init.ravel(), u0[free].ravel()])
    unit = 1.0 / np.maximum(scale, 1e-300) ** 2
    w = np.maximum(weights, 0.05)
    for _ in range(rounds):
        # sparse normal equations, solved directly: along a sequence the system is a long
        # chain whose condition number grows with its length, which iterative solvers dislike
        # (plus two steps of iterative refinement on the original rows, for full accuracy)
        W3 = np.repeat(w * unit, 3)
        N = (A.T @ diags(W3) @ A).tocsc()
        N = N + diags(np.full(N.shape[0], 1e-13 * max(N.diagonal().max(), 1e-300)))
        lu = splu(N)
        for _ in range(3):
            x = x + lu.solve(A.T @ (W3 * (b - A @ x)))
        e = np.linalg.norm((A @ x - b).reshape(k, 3), axis=1) / np.maximum(scale, 1e-300)
        sigma = max(1.4826 * float(np.median(e)), 1e-300)
        w = 1.0 / (1.0 + (e / (3.0 * sigma)) ** 2)
    C = x[:3 * n_c].reshape(n_c, 3)
    return C if np.all(np.isfinite(C)) else init


def _compose_to_root(parent: np.ndarray, T: np.ndarray, normalise: bool) -> np.ndarray:
    """Pointer jumping: T_root[v] = T[root..] ... T[parent(v)] T[v], in log(depth) batched steps."""
    anc = parent.copy()
    T = T.copy()
    while True:
        todo = np.flatnonzero(anc != anc[anc])
        if len(todo) == 0:
            break
        a = anc[todo]
        T[todo] = T[a] @ T[todo]
        if normalise:
            T[todo] /= np.linalg.norm(T[todo], axis=(1, 2), keepdims=True)
        anc[todo] = anc[a]
    return T


def stitch(triplets: np.ndarray, n: int, quality: np.ndarray, P: np.ndarray | None = None,
           R: np.ndarray | None = None, C: np.ndarray | None = None, min_cameras: int = 3,
           rotations=None) -> list[Stitched]:
    """Stitch per-triplet cameras into one frame per connected component, largest first.

    Give P (m, 3, 3, 4) for projective triplets, or R (m, 3, 3, 3) and C (m, 3, 3)
    for Euclidean ones. Triplets with non-finite quality are left out.
    `rotations(ids, R)`, if given, returns better rotations for a component's
    cameras than the stitched ones R; its centres are then solved with them.
    """
    euclidean = P is None
    triplets = np.sort(np.asarray(triplets, int), axis=1)
    usable = np.flatnonzero(np.isfinite(quality))
    if len(usable) == 0:
        return []
    tri = triplets[usable]
    q = quality[usable]
    m = len(tri)
    parent, depth, labels = _bfs_tree(tri, q, n)
    child = np.flatnonzero(parent != np.arange(m))
    T = np.repeat(np.eye(4)[None], m, 0)
    if len(child):
        pos_c, pos_p = _shared(tri[child], tri[parent[child]])
        rows = np.arange(len(child))[:, None]
        if euclidean:
            Rl, Cl = R[usable], C[usable]
            T[child] = _similarity_edge(Rl[child][rows, pos_c], Cl[child][rows, pos_c],
                                        Rl[parent[child]][rows, pos_p], Cl[parent[child]][rows, pos_p])
        else:
            Pl = P[usable]
            T[child] = _projective_edge(Pl[child][rows, pos_c], Pl[parent[child]][rows, pos_p])
    T = _compose_to_root(parent, T, normalise=not euclidean)
    out = []
    if euclidean:  # a degenerate edge (its shared centres coincide) has scale 0: drop what hangs on it
        det = np.linalg.det(T[:, :3, :3])
        placed = np.isfinite(det) & (det > 1e-30 * np.median(np.abs(det[np.isfinite(det)]) + 1e-300))
        labels = np.where(placed, labels, -1)
    for lab in np.unique(labels[labels >= 0]):
        members = np.flatnonzero(labels == lab)
        cams = tri[members].ravel()
        if len(np.unique(cams)) < min_cameras:
            continue
        tri_of = np.repeat(members, 3)
        slot = np.tile(np.arange(3), len(members))
        Tm = T[tri_of]
        if euclidean:
            Rl, Cl = R[usable], C[usable]
            scale = np.cbrt(np.linalg.det(Tm[:, :3, :3]))
            Rot = Tm[:, :3, :3] / scale[:, None, None]
            Rg = Rl[tri_of, slot] @ np.swapaxes(Rot, 1, 2)
            Cg = np.einsum("kij,kj->ki", Tm[:, :3, :3], Cl[tri_of, slot]) + Tm[:, :3, 3]
            ids, w = _consensus_weights(cams, Cg, q[tri_of], q[tri_of] < NO_MATCHES_PENALTY)
            Cm = _group_sum(cams, Cg * w[:, None], ids) / _group_sum(cams, w, ids)[:, None]
            Rm = project_to_so3(_group_sum(cams, (Rg * w[:, None, None]).reshape(-1, 9), ids).reshape(-1, 3, 3))
            if rotations is not None:  # better rotations: each triplet's frame is fitted to them again
                Rm = rotations(ids, Rm)
                pos = np.searchsorted(ids, tri[members])
                Q = project_to_so3(np.einsum("tkji,tkjl->til", Rm[pos], Rl[members]))  # sum_k R_k^T R_local,tk
                Rot = np.repeat(Q, 3, axis=0)
            root = int(np.argmin(depth[members]))
            log_s = _scale_averaging(tri[members], Cl[members], np.log(scale[::3]), q[members] < NO_MATCHES_PENALTY,
                                     root, n)
            Cm = _joint_centres(cams, ids, Rot, Tm[:, :3, 3], Cl[tri_of, slot], np.exp(np.repeat(log_s, 3)), Cm, w,
                                tri_of, root=members[root])
            out.append(Stitched(ids, None, Rm, Cm, usable[members], depth[members]))
        else:
            Pg = P[usable][tri_of, slot] @ np.linalg.inv(Tm)
            Pg /= np.linalg.norm(Pg, axis=(1, 2), keepdims=True)
            # one sign per camera: that of its first placement (smallest depth, best quality)
            key = np.lexsort((q[tri_of], depth[tri_of], cams))
            first = key[np.r_[True, cams[key][1:] != cams[key][:-1]]]
            ref = dict(zip(cams[first].tolist(), first.tolist()))
            refs = np.array([ref[c] for c in cams.tolist()])
            Pg *= np.sign(np.sum(Pg * Pg[refs], axis=(1, 2)))[:, None, None]
            flat = Pg.reshape(-1, 12)
            ids, w = _consensus_weights(cams, flat, q[tri_of], q[tri_of] < NO_MATCHES_PENALTY)
            Pm = (_group_sum(cams, flat * w[:, None], ids) / _group_sum(cams, w, ids)[:, None]).reshape(-1, 3, 4)
            Pm /= np.linalg.norm(Pm, axis=(1, 2), keepdims=True)
            out.append(Stitched(ids, Pm, None, None, usable[members], depth[members]))
    return sorted(out, key=lambda s: len(s.cameras), reverse=True)
