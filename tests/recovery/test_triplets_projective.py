"""The canonical frame of a collinear projective triplet: chosen by the scene, not by signs that rounding picks."""

import numpy as np
import pytest

from core.nview import PairBlocks, hartley_normalisers, normalise_blocks
from core.projective import cameras_collinear_canonical
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure


def _triplet(layout):
    s = make_scene(SceneOptions(layout=layout, n_cameras=3, n_points=200, seed=2))
    g = measure(s, MeasureOptions(exact=True, calibrated=False))
    N = hartley_normalisers(g.keypoints, g.sizes)
    M = normalise_blocks(PairBlocks(3, g.pairs, g.F), N).triplet_matrices(np.array([[0, 1, 2]]))
    seen = s.visible.all(axis=0)
    px = s.project(np.arange(2))[:, seen]
    x = [np.einsum("ij,kj->ki", N[i], np.c_[px[i], np.ones(seen.sum())]) for i in range(2)]
    x = [v / v[:, 2:] for v in x]
    return M, np.zeros(len(x[0]), int), x[0], x[1]


def _unit(A):
    A = A / np.linalg.norm(A)
    return A * np.sign(A.ravel()[np.argmax(np.abs(A))])


def _other_signs(svd):
    """An SVD that returns the other valid sign of the last singular vectors, as other LAPACK kernels may."""
    def flipped(a, *args, **kwargs):
        out = svd(a, *args, **kwargs)
        if not isinstance(out, tuple) and not hasattr(out, "U"):
            return out
        u, s, vt = (np.array(v) for v in out)
        m, n = u.shape[-1], vt.shape[-2]
        if m >= n:
            u[..., :, -1] *= -1
        if n >= m:
            vt[..., -1, :] *= -1
        return u, s, vt
    return flipped


@pytest.mark.parametrize("layout", ["line", "random"])
def test_the_frame_does_not_follow_the_signs_of_the_tensors_or_of_their_svd(layout, monkeypatch):
    M, owner, xa, xb = _triplet(layout)
    Pa, _, Mc, ec = cameras_collinear_canonical(M, owner, xa, xb)
    variants = []
    for block in ((0, 3), (3, 6)):  # F_ab or F_bc with the other sign: the same tensor
        Mf = M.copy()
        r, c = block
        Mf[:, r:r + 3, c:c + 3] *= -1
        Mf[:, c:c + 3, r:r + 3] *= -1
        variants.append(cameras_collinear_canonical(Mf, owner, xa, xb))
    monkeypatch.setattr(np.linalg, "svd", _other_signs(np.linalg.svd))
    variants.append(cameras_collinear_canonical(M, owner, xa, xb))
    for Pa2, _, Mc2, _ in variants:
        # the same cameras up to the scale of each, and the same frame: the same left 3x3 blocks
        assert np.allclose(_unit(Pa2[0, :, :3]), _unit(Pa[0, :, :3]), atol=1e-9)
        assert np.allclose(_unit(Mc2[0, :, :3]), _unit(Mc[0, :, :3]), atol=1e-9)


def test_the_matches_lie_in_front_of_both_cameras_in_the_chosen_frame():
    M, owner, xa, xb = _triplet("line")
    Pa, Pb, _, _ = cameras_collinear_canonical(M, owner, xa, xb)
    # oriented depths (Hartley and Zisserman 6.2.3): sign(det A) w T for camera [A | a], P X = w x
    X = np.linalg.svd(np.stack([np.stack([xa[k, 0] * Pa[0, 2] - Pa[0, 0], xa[k, 1] * Pa[0, 2] - Pa[0, 1],
                                          xb[k, 0] * Pb[0, 2] - Pb[0, 0], xb[k, 1] * Pb[0, 2] - Pb[0, 1]])
                                for k in range(len(xa))]))[2][:, -1]
    da = np.sign(np.linalg.det(Pa[0, :, :3])) * (X @ Pa[0, 2]) * X[:, 3]
    db = (X @ Pb[0, 2]) * X[:, 3]
    assert np.all(da * db > 0)
