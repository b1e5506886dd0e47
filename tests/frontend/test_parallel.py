"""The process pool: results in input order, progress, and cancellation between items."""

import pytest

from core.errors import Cancelled
from core.frontend.run import parallel_map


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
