"""The process pool: results in input order, progress, and cancellation between items; long jobs in processes
of their own, stopped at once."""

import logging
import multiprocessing
import os
import time

import pytest

from core.errors import Cancelled, ReconstructionError
from core.parallel import parallel_map, run_in_processes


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


def test_cancel_does_not_wait_for_the_items_that_are_running():
    """Cancel terminates the pool's workers: a long item in flight does not hold it up."""
    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        parallel_map(time.sleep, [(60,)] * 4, threads=2, cancel=lambda: time.perf_counter() - t0 > 1.0)
    assert time.perf_counter() - t0 < 15
    deadline = time.perf_counter() + 5
    while multiprocessing.active_children() and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert not multiprocessing.active_children()


def test_synthetic_measurement_does_not_depend_on_threads():
    """The scale benchmark measures its scenes in a pool; the graph must be the one a single process gives."""
    import numpy as np

    from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure

    scene = make_scene(SceneOptions(layout="kitti", n_cameras=10, n_points=300, seed=3))
    one, two = (measure(scene, MeasureOptions(noise_px=0.5, outlier_fraction=0.1, seed=1, threads=t)) for t in (1, 2))
    assert len(one.pairs) > 20 and np.array_equal(one.pairs, two.pairs)
    assert np.array_equal(one.E, two.E) and np.array_equal(one.F, two.F)
    assert all(np.array_equal(a, b) for a, b in zip(one.inliers, two.inliers))


def _square_and_say_so(k, report):
    logging.getLogger("core.test_job").warning("job %d at work", k)
    report(0.5, f"half of job {k}")
    return k * k


def _fail(how, report):
    if how == "linea":
        raise ReconstructionError("no model in this window")
    if how == "die":
        os._exit(3)
    raise ValueError("a bug")


def _sleep(seconds, report):
    report(0.0, "asleep")
    time.sleep(seconds)


@pytest.mark.parametrize("threads", [1, 2])
def test_jobs_in_processes_keep_order_and_forward_progress_and_logs(threads, caplog):
    seen = []
    with caplog.at_level(logging.INFO, logger="core"):
        out = run_in_processes(_square_and_say_so, [(k,) for k in range(4)], threads,
                               on_progress=lambda k, f, m: seen.append((k, f, m)))
    assert out == [0, 1, 4, 9]
    assert sorted(seen) == [(k, 0.5, f"half of job {k}") for k in range(4)]
    assert sorted(r.getMessage() for r in caplog.records if r.name == "core.test_job") == [
        f"job {k} at work" for k in range(4)]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="core"):  # labelled: a job's warning is not the run's own
        run_in_processes(_square_and_say_so, [(k,) for k in range(2)], threads, labels=["left", "right"])
    assert sorted(r.getMessage() for r in caplog.records if r.name == "core.test_job") == [
        "left: job 0 at work", "right: job 1 at work"]


def test_a_job_that_fails_or_dies_is_an_error_here():
    with pytest.raises(ReconstructionError, match="no model in this window"):
        run_in_processes(_fail, [("linea",)])
    with pytest.raises(ReconstructionError, match="(?s)a worker process failed.*ValueError: a bug"):
        run_in_processes(_fail, [("bug",)])
    with pytest.raises(ReconstructionError, match="without an answer"):
        run_in_processes(_fail, [("die",)])
    assert not multiprocessing.active_children()


def test_cancel_terminates_running_jobs_at_once():
    started = []
    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        run_in_processes(_sleep, [(60,), (60,), (60,)], threads=2, cancel=lambda: len(started) == 2,
                         on_progress=lambda k, f, m: started.append(k))
    assert time.perf_counter() - t0 < 20 and sorted(started) == [0, 1]  # the third never started
    assert not multiprocessing.active_children()
