"""Fixtures for the desktop application's tests (pytest-qt, under Xvfb).

One real run is shared by most tests: a 6-frame subset of the bundled KITTI
sample, method VC with virtual cameras on (so there are collinear triplets and virtual cameras),
run through the real window and its worker threads. While it runs, a
heartbeat timer on the GUI thread records the longest gap between event
loop turns per stage, and the window is resized and repainted in every
stage, so the responsiveness test reads what actually happened.

GUI tests need a display: run them with `xvfb-run -a python -m pytest tests/app`.
Without one they are skipped (a QApplication without a display would abort
the whole test process).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from app_helpers import RunProbe, copy_sample, have_display, make_window, wait_until


def pytest_collection_modifyitems(config, items):
    if have_display():
        return
    skip = pytest.mark.skip(reason="needs a display: run under xvfb-run (pyvistaqt needs OpenGL, not offscreen Qt)")
    for item in items:
        if "gui" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _cache_dir(tmp_path_factory):
    """Session caches of the app go to a temporary folder, not ~/.cache."""
    old = os.environ.get("LINEA_CACHE_DIR")
    os.environ["LINEA_CACHE_DIR"] = str(tmp_path_factory.mktemp("linea-cache"))
    yield
    if old is None:
        os.environ.pop("LINEA_CACHE_DIR", None)
    else:
        os.environ["LINEA_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def sample6(tmp_path_factory) -> Path:
    return copy_sample(tmp_path_factory.mktemp("kitti6") / "kitti06-6")


@pytest.fixture(scope="session")
def themed_app(qapp):
    from app import style

    style.apply_theme(qapp)
    return qapp


@pytest.fixture(scope="session")
def finished(themed_app, sample6):
    """A window that opened the 6-frame sample and ran VC through its worker threads."""
    w = make_window()
    assert w.open_path(sample6)
    s = w.settings
    s.method.setCurrentIndex(s.method.findData("vc"))
    s.virtual.setCurrentIndex(s.virtual.findData("on"))  # calibrated "auto" would leave them out
    assert s.calibration_source() == "file"  # calib.txt found in the folder
    probe = RunProbe(w)
    outcomes = []
    w.run_finished.connect(outcomes.append)
    t0 = time.perf_counter()
    assert w.run()
    assert wait_until(lambda: outcomes, 240), "the run did not finish"
    probe.stop()
    elapsed = time.perf_counter() - t0
    assert outcomes == ["done"], (outcomes, w.last_error, w.log_panel.plain_text()[-2000:])
    wait_until(lambda: False, 0.5)  # let the views render
    w.probe = probe
    w.run_seconds = elapsed
    yield w
    w.close()
