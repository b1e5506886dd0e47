"""Pure rotation and cameras standing still are detected: no reconstruction scaled by noise."""

import numpy as np
import pytest

from core.errors import ReconstructionError
from core.graph.baseline import no_baseline_pairs
from core.pipeline import screen_baselines
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


@pytest.mark.parametrize("calibrated", [True, False])
def test_pure_rotation_is_refused(calibrated):
    s = make_scene(SceneOptions(layout="random", n_cameras=6, n_points=1500))
    s.C[:] = s.C[0]  # a tripod head turning: one centre
    g = measure(s, MeasureOptions(noise_px=0.5, calibrated=calibrated, min_common=20))
    with pytest.raises(ReconstructionError, match="did not move"):
        screen_baselines(g)


@pytest.mark.parametrize("calibrated", [True, False])
def test_normal_motion_keeps_every_pair(calibrated):
    for layout in ("kitti", "ring", "mixed"):
        s = make_scene(SceneOptions(layout=layout, n_cameras=10, n_points=1500))
        g = measure(s, MeasureOptions(noise_px=0.5, calibrated=calibrated))
        bad, why = no_baseline_pairs(g)
        assert not bad.any(), (layout, why["values"])


def test_a_parked_car_loses_only_its_stationary_pairs():
    s = make_scene(SceneOptions(layout="kitti", n_cameras=10, n_points=1500))
    s.C[5] = s.C[4]  # frames 4 and 5 taken at the same place
    s.R[5] = s.R[4]
    g = measure(s, MeasureOptions(noise_px=0.5, calibrated=True))
    kept = screen_baselines(g)
    dropped = kept.info["no_baseline_pairs"]
    assert dropped == [["cam0004.png", "cam0005.png"]]
    assert len(kept.pairs) == len(g.pairs) - 1
