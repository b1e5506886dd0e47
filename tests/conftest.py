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
