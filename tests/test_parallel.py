"""The process pool: results in input order, progress, and cancellation between items."""

import pytest

from core.errors import Cancelled
from core.parallel import parallel_map


def test_pool_keeps_order_and_reports_progress():
    seen = []
    out = parallel_map(pow, [(k, 2) for k in range(30)], threads=2, progress=lambda f, m: seen.append((f, m)),
                       message="squares")
    assert out == [k * k for k in range(30)]
    assert [f for f, _ in seen] == sorted(f for f, _ in seen) and seen[-1] == (1.0, "squares 30/30")


@pytest.mark.parametrize("threads", [1, 2])
def test_cancel_stops_between_items(threads):
    got = []
    with pytest.raises(Cancelled):
        parallel_map(pow, [(k, 2) for k in range(1000)], threads=threads, cancel=lambda: len(got) >= 3,
                     on_result=lambda k, r: got.append(r))
    assert 3 <= len(got) < 1000


def test_synthetic_measurement_does_not_depend_on_threads():
    """The scale benchmark measures its scenes in a pool; the graph must be the one a single process gives."""
    import numpy as np

    from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure

    scene = make_scene(SceneOptions(layout="kitti", n_cameras=10, n_points=300, seed=3))
    one, two = (measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, seed=1, threads=t)) for t in (1, 2))
    assert len(one.pairs) > 20 and np.array_equal(one.pairs, two.pairs)
    assert np.array_equal(one.E, two.E) and np.array_equal(one.F, two.F)
    assert all(np.array_equal(a, b) for a, b in zip(one.inliers, two.inliers))
