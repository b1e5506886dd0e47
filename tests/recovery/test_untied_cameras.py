"""Cameras that no shared points tie together: separate models, never an internal error."""

import logging

import numpy as np

from core.evaluate import pose_errors
from core.graph.cover import build_cover
from core.tracks import Tracks, build_tracks, tied_groups
from core.solver import average_tensors, recover_models
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
from tests.helpers import mean_baseline


def _cut(tracks: Tracks, side: np.ndarray) -> Tracks:
    """Each track keeps only its observations on the side (of the boolean `side` over images) where it has more."""
    on = side[tracks.image]
    more = np.bincount(tracks.track[on], minlength=tracks.n_tracks) > np.bincount(tracks.track[~on], minlength=tracks.n_tracks)
    keep = on == more[tracks.track]
    t = Tracks(tracks.track[keep], tracks.image[keep], tracks.keypoint[keep], tracks.xy[keep], tracks.n_tracks)
    return t.select(t.lengths >= 2)


def test_tied_groups_needs_five_shared_points_per_tie():
    # images 0-1-2 share points pairwise, 3 shares four points with 2, 4 none
    track = np.r_[np.repeat(np.arange(6), 3), np.repeat(np.arange(6, 10), 2)]
    image = np.r_[np.tile([0, 1, 2], 6), np.tile([2, 3], 4)]
    t = Tracks(track, image, np.arange(len(track)), np.zeros((len(track), 2)), 10)
    assert tied_groups(t, 5).tolist() == [0, 0, 0, -1, -1]
    assert tied_groups(t, 5, min_shared=4).tolist() == [0, 0, 0, 0, -1]


def test_a_model_whose_halves_share_no_points_is_split_exactly(caplog):
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=12, n_points=960, seed=0))
    graph = measure(scene, MeasureOptions(calibrated=True, exact=True))
    tracks = build_tracks(graph)
    cut = _cut(tracks, np.arange(12) >= 6)  # the tensors still join the halves, the points do not
    assert set(tied_groups(cut, 12)[:6]).isdisjoint(tied_groups(cut, 12)[6:])
    avg = average_tensors(graph, build_cover(graph, "vc"), None)
    with caplog.at_level(logging.WARNING, logger="core.solver"):
        models = recover_models(graph, cut, avg)
    assert "shared points do not tie" in caplog.text
    assert sorted(np.flatnonzero(m.registered).tolist() for m in models) == [list(range(6)), list(range(6, 12))]
    for m in models:  # each half on its own is exact
        e = pose_errors(m.R, m.C, m.registered, scene.R, scene.C)
        assert e.mean_position / mean_baseline(scene) < 1e-6


def test_a_singular_centre_re_solve_leaves_the_stitched_centres(monkeypatch, caplog):
    import core.solver as solver

    def singular(*args, **kwargs):
        raise RuntimeError("Factor is exactly singular")  # what SuperLU raises

    monkeypatch.setattr(solver, "refine_positions", singular)
    scene = make_scene(SceneOptions(layout="mixed", n_cameras=12, n_points=960, seed=0))
    graph = measure(scene, MeasureOptions(calibrated=True, exact=True))
    avg = average_tensors(graph, build_cover(graph, "vc"), None)
    with caplog.at_level(logging.WARNING, logger="core.solver"):
        (model,) = recover_models(graph, build_tracks(graph), avg)
    assert "the stitched centres stand" in caplog.text and model.info["cameras_from"] == "stitched"
    assert model.n_registered == 12
