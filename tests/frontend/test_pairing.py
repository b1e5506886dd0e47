"""Pair lists: sequential neighbours in natural-sort order, or all pairs."""

import numpy as np
import pytest

from core.frontend.pairing import exhaustive_pairs, make_pairs, sequential_pairs


def test_sequential_pairs_are_the_neighbours_within_the_overlap():
    p = sequential_pairs(6, 2)
    assert p.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4], [3, 5], [4, 5]]
    big = sequential_pairs(1000, 10)
    assert len(big) == sum(1000 - d for d in range(1, 11))
    assert np.all((big[:, 1] - big[:, 0] >= 1) & (big[:, 1] - big[:, 0] <= 10))
    assert len(np.unique(big, axis=0)) == len(big)


def test_overlap_longer_than_the_sequence_is_exhaustive():
    np.testing.assert_array_equal(sequential_pairs(5, 10), exhaustive_pairs(5))
    assert len(exhaustive_pairs(7)) == 21 and sequential_pairs(1, 3).shape == (0, 2)


def test_make_pairs_checks_its_options():
    assert len(make_pairs(4, "exhaustive")) == 6
    with pytest.raises(ValueError, match="pairing"):
        make_pairs(4, "vocab")
    with pytest.raises(ValueError, match="overlap"):
        sequential_pairs(4, 0)
