"""Descriptor matching: the ratio test drops ambiguous matches, the mutual check drops one-sided ones."""

import numpy as np

from core.frontend.matching import MatchOptions, match_descriptors


def _descriptors(n, rng):
    d = np.abs(rng.normal(size=(n, 128))).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_noisy_permuted_copies_are_matched_back():
    rng = np.random.default_rng(0)
    a = _descriptors(3000, rng)
    perm = rng.permutation(3000)
    b = a[perm] + rng.normal(scale=0.01, size=a.shape).astype(np.float32)
    m = match_descriptors(a, b)
    assert len(m) > 2900
    np.testing.assert_array_equal(perm[m[:, 1]], m[:, 0])  # b[k] is a[perm[k]]


def test_ratio_test_rejects_ambiguous_matches():
    rng = np.random.default_rng(1)
    a = _descriptors(200, rng)
    noise = lambda n: rng.normal(scale=0.01, size=(n, 128)).astype(np.float32)  # noqa: E731
    b = np.concatenate([a + noise(200), a[:50] + noise(50)])  # the first 50 have two equally close copies
    m = match_descriptors(a, b, MatchOptions(ratio=0.8, mutual=False))
    assert set(m[:, 0]) == set(range(50, 200))


def test_mutual_check_keeps_one_match_per_target():
    rng = np.random.default_rng(2)
    b = _descriptors(100, rng)
    a = np.concatenate([b[:10] + 0.001, b[:10] + 0.05])  # two queries want each of b[0..9]
    one_sided = match_descriptors(a, b, MatchOptions(ratio=0.99, mutual=False))
    mutual = match_descriptors(a, b, MatchOptions(ratio=0.99, mutual=True))
    assert len(one_sided) == 20 and len(mutual) == 10
    assert set(mutual[:, 0]) == set(range(10))  # the closer query wins


def test_blocks_give_the_same_result_as_one_product(monkeypatch):
    import core.frontend.matching as mm

    rng = np.random.default_rng(3)
    a, b = _descriptors(700, rng), _descriptors(900, rng)
    b[:300] = a[:300] + rng.normal(scale=0.02, size=(300, 128)).astype(np.float32)
    full = match_descriptors(a, b)
    monkeypatch.setattr(mm, "_BLOCK", 64)
    np.testing.assert_array_equal(match_descriptors(a, b), full)
    assert match_descriptors(a[:1], b).shape == (0, 2)
