"""Fixtures of the io tests."""

import pytest

from io_scenes import model_from_scene


@pytest.fixture
def metric_model():
    return model_from_scene()
