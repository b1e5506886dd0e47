"""Paths to the shared datasets for the front-end tests (a uniquely named module: conftest names clash)."""

import os
from pathlib import Path

import pytest


def data_path(*parts) -> Path:
    """A file of the shared datasets (LINEA_DATA overrides the location); the test is skipped when it is absent."""
    root = Path(os.environ.get("LINEA_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))
    p = root.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"dataset not available: {p}")
    return p
