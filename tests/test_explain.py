"""Core's records of a run (`core.explain`): what the views and the inspector show, without Qt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import explain
from core.graph.triplet_graph import triplets_sharing_a_pair
from tests.helpers import synthetic_result


@pytest.fixture(scope="module")
def mixed():
    return synthetic_result("mixed")


def test_line_scale_of_collinear_triplets_follows_the_scene(mixed):
    """The position of c along its triplet's line, from the matches and in the model, against the scene's truth."""
    from core.synthetic import SceneOptions, make_scene

    scene = make_scene(SceneOptions(layout="mixed", n_cameras=8, n_points=480, seed=1))  # as synthetic_result("mixed")
    ks = np.flatnonzero(mixed.cover.kept & mixed.cover.collinear)
    assert len(ks) >= 3
    for k in ks:
        info = explain.triplet_record(mixed, int(k))
        ls = explain.line_scale(mixed, info)
        a, b, c = info.cameras
        truth = np.linalg.norm(scene.C[c] - scene.C[b]) / np.linalg.norm(scene.C[b] - scene.C[a])
        assert ls.n_matches > 100 and ls.model_stage == "before BA"
        assert abs(ls.from_matches / truth - 1) < 0.02  # 0.3 px noise: measured within 0.5 %
        assert abs(ls.in_model / truth - 1) < 0.02  # measured within 0.5 %
        assert abs(ls.from_match / truth - 1) < 0.3  # one match: measured up to 14 % off


def test_what_the_virtual_cameras_changed_shows_where_they_matter():
    """Issue 14 item 5: on the paper's chain they move a collinear triplet's cameras; where the centres are
    re-solved from all tracks they change (next to) nothing, which the inspector must be able to show."""
    shifts = {}
    for refine in ("none", "tracks"):
        r = synthetic_result("mixed", n=10, refine=refine)
        without = explain.models_without_virtual_cameras(r)
        assert r.averaged.virtual is not None and r.averaged.virtual.n > 0
        effects = [explain.virtual_effect(r, explain.triplet_record(r, int(k)), without)
                   for k in r.averaged.virtual.anchor]
        effects = [e for e in effects if e is not None]
        assert effects and all(e.ratio is not None and np.isfinite(e.reprojection_px).all() for e in effects)
        shifts[refine] = max(e.centre_shift for e in effects)
    assert shifts["tracks"] < 1e-4 < shifts["none"], shifts


def test_view_data(mixed):
    r = mixed
    roles = explain.camera_roles(r)
    assert set(roles) <= {"normal", "collinear", "unregistered"} and "collinear" in roles
    res = explain.pair_residuals(r)
    used = explain.averaged_pairs(r)
    assert np.all(np.isfinite(res[used])) and np.all(np.isnan(res[~used]))
    assert np.all(res[used] < 0.5)
    adj = explain.cover_edges(r)
    t = r.cover.triplets
    for a, b in adj:
        assert len(set(t[a]) & set(t[b])) == 2
    k = int(np.flatnonzero(r.cover.kept & r.cover.collinear)[0])
    info = explain.triplet_record(r, k)
    assert info.collinear and info.angle_deg < info.angle_threshold_deg
    assert info.virtual is not None and info.match is not None and info.match_is_virtual
    assert info.virtual_centre is not None and np.all(np.isfinite(info.virtual_centre))
    # the chosen match satisfies the epipolar lines drawn through it (to pixel noise)
    for img in range(3):
        x = np.r_[info.match[img], 1.0]
        for q in range(2):
            l = info.epipolar_lines[img, q]
            assert abs(l @ x) / np.hypot(l[0], l[1]) < 5.0
    assert explain.line_scale(r, explain.triplet_record(r, int(np.flatnonzero(~r.cover.collinear)[0]))) is None
    g = explain.triplet_record(r, int(np.flatnonzero(r.cover.kept & ~r.cover.collinear)[0]))
    assert not g.collinear and g.virtual is None and g.angle_deg >= g.angle_threshold_deg
    assert math.isfinite(g.averaging_residual)


def test_triplets_sharing_a_pair_is_every_neighbour_once():
    rng = np.random.default_rng(4)
    t = np.unique(np.sort(np.stack([rng.choice(9, 3, replace=False) for _ in range(60)]), axis=1), axis=0)
    brute = {(u, v) for u in range(len(t)) for v in range(u + 1, len(t)) if len(set(t[u]) & set(t[v])) == 2}
    got = triplets_sharing_a_pair(t)
    assert len(got) == len(brute) and set(map(tuple, got.tolist())) == brute
    assert triplets_sharing_a_pair(t[:1]).shape == (0, 2)


def test_the_shown_match_is_the_one_vc_chose_or_would_choose(mixed):
    """The inspector shows the match behind a virtual camera, and for an R4 run the one VC's rule picks there."""
    v = mixed.averaged.virtual
    for i, k in enumerate(v.anchor):
        rec = explain.triplet_record(mixed, int(k))
        assert rec.match_is_virtual and np.array_equal(rec.match, mixed.inputs.tracks.xy[v.obs[i]])
    r4 = synthetic_result("mixed", method="r4")
    k = int(np.flatnonzero(r4.cover.kept & r4.cover.collinear)[0])
    rec = explain.triplet_record(r4, k)
    assert r4.averaged.virtual is None and rec.virtual is None and not rec.match_is_virtual
    # the same triplet in the VC run has a virtual camera built from that very match
    same = [i for i, t in enumerate(v.triplet) if np.array_equal(t, np.sort(r4.cover.triplets[k]))]
    if same:
        assert np.array_equal(rec.match, mixed.inputs.tracks.xy[v.obs[same[0]]])


def test_the_app_uses_only_core_s_public_face():
    """Issue 17: app/ imports the pipeline, the option and method types, the errors, the records and I/O, and the
    runner of long jobs in a child process (the GUI's bundle adjustment)."""
    import ast
    from pathlib import Path

    whole = {"core", "core.pipeline", "core.methods", "core.errors", "core.progress", "core.explain", "core.cli",
             "core.io", "core.io.archive", "core.io.output"}
    options_only = {"core.frontend.run": {"FrontendOptions"}, "core.graph.cover": {"CoverOptions"},
                    "core.solver": {"SolverOptions", "VIRTUAL_CAMERAS"}, "core.parallel": {"run_in_processes"}}
    wrong = []
    for f in (Path(__file__).resolve().parents[1] / "app").rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "core"):
                continue
            for a in node.names:
                mod = f"core.{a.name}" if node.module == "core" and a.name != "__version__" else node.module
                if mod not in whole and a.name not in options_only.get(mod, ()):
                    wrong.append(f"{f.name}: from {node.module} import {a.name}")
    assert not wrong, wrong


def test_placements_say_how_each_camera_was_placed(mixed):
    """Triplets by default; the images a model's info lists as resected or anchored, by those; '' unregistered."""
    from dataclasses import replace

    r = mixed
    assert explain.placements(r) == ["triplets" if reg else "" for reg in explain.registered(r)]
    m = r.models[0]
    reg = np.flatnonzero(m.registered)
    moved = replace(r, models=[replace(m, info=dict(m.info, resected=[int(reg[0]), int(reg[1])],
                                                     anchored=[int(reg[1])])), *r.models[1:]])
    placed = explain.placements(moved)
    assert placed[reg[0]] == "points" and placed[reg[1]] == "pair" and placed[reg[2]] == "triplets"
