"""Shared fixtures: synthetic scenes and paths to the real datasets."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("LINEA_DATA", REPO.parent / "shared" / "data"))


def data_path(*parts) -> Path:
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"dataset not available: {p}")
    return p


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


GUI_TESTS = REPO / "tests" / "app"


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (`--dist loadgroup`): each file on one worker, and every GUI test on the same one.

    A file's module fixtures (a KITTI run, a finished window) are then built
    once. The GUI tests share one X display, and its pointer is global: two
    of them at once move each other's mouse (a hover test failed so).
    """
    for item in items:
        gui = "gui" in item.keywords or Path(item.path).is_relative_to(GUI_TESTS)
        item.add_marker(pytest.mark.xdist_group("gui" if gui else item.nodeid.split("::")[0]))
