"""The n-view bifocal matrix, stored sparsely as pair blocks.

The n-view matrix is symmetric with zero diagonal blocks: block (i, j) is
F_ij and block (j, i) is F_ij^T. Only the blocks i < j are stored, keyed by
pair, so memory grows with the number of pairs and not with n^2.

Also here: per-image normalisation (Hartley) with its inverse, unit-Frobenius
block scaling, and the spectral conditions of the paper (rank 6 and 3+/3-
eigenvalues in general position; rank 4, 2+/2- and rank-2 block rows for
collinear F, Theorem 2; eigenvalues l, l, -l, -l and the 3x2 block condition
for collinear E, Theorem 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import skew, unit_frobenius
from .projective import fundamental_product, realising_cameras, skew_equations


@dataclass
class PairBlocks:
    """Blocks F_ij for the listed pairs i < j; (j, i) is the implied transpose."""

    n: int
    pairs: np.ndarray  # (P, 2) int, i < j
    blocks: np.ndarray  # (P, 3, 3)

    def __post_init__(self):
        self.pairs = np.asarray(self.pairs, dtype=int).reshape(-1, 2)
        self.blocks = np.asarray(self.blocks, dtype=float).reshape(-1, 3, 3)
        if np.any(self.pairs[:, 0] >= self.pairs[:, 1]):
            raise ValueError("pair blocks need i < j")
        self._index = {(int(i), int(j)): p for p, (i, j) in enumerate(self.pairs)}

    def index(self, i, j) -> np.ndarray:
        """Pair indices for arrays of (i, j) with i < j; -1 where missing."""
        i, j = np.broadcast_arrays(np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64))
        if len(self.pairs) == 0:
            return -np.ones(i.shape, dtype=int)
        keys = self.pairs[:, 0].astype(np.int64) * self.n + self.pairs[:, 1]
        order = np.argsort(keys)
        key = i * self.n + j
        pos = np.minimum(np.searchsorted(keys[order], key), len(keys) - 1)
        return np.where(keys[order][pos] == key, order[pos], -1)

    def block(self, i: int, j: int) -> np.ndarray:
        if i < j:
            return self.blocks[self._index[(i, j)]]
        return self.blocks[self._index[(j, i)]].T

    def dense(self) -> np.ndarray:
        """The full 3n x 3n matrix, for small n (tests, display)."""
        M = np.zeros((3 * self.n, 3 * self.n))
        for (i, j), b in zip(self.pairs, self.blocks):
            M[3 * i:3 * i + 3, 3 * j:3 * j + 3] = b
            M[3 * j:3 * j + 3, 3 * i:3 * i + 3] = b.T
        return M

    @classmethod
    def from_dense(cls, M: np.ndarray, tol: float = 0.0) -> "PairBlocks":
        n = M.shape[0] // 3
        B = M.reshape(n, 3, n, 3).transpose(0, 2, 1, 3)
        i, j = np.triu_indices(n, 1)
        blocks = B[i, j]
        keep = np.abs(blocks).max(axis=(1, 2)) > tol
        return cls(n, np.stack([i[keep], j[keep]], 1), blocks[keep])

    def copy(self, blocks: np.ndarray | None = None) -> "PairBlocks":
        return PairBlocks(self.n, self.pairs.copy(), self.blocks.copy() if blocks is None else blocks)

    def unit_frobenius(self) -> "PairBlocks":
        return self.copy(unit_frobenius(self.blocks))

    def triplet_pair_index(self, triplets: np.ndarray) -> np.ndarray:
        """(m, 3) pair indices of blocks (a,b), (a,c), (b,c) of sorted triplets (a<b<c)."""
        t = np.sort(np.asarray(triplets, dtype=int), axis=1)
        idx = np.stack([self.index(t[:, 0], t[:, 1]), self.index(t[:, 0], t[:, 2]), self.index(t[:, 1], t[:, 2])], axis=1)
        if np.any(idx < 0):
            raise ValueError("a triplet uses a pair that has no block")
        return idx

    def triplet_matrices(self, triplets: np.ndarray) -> np.ndarray:
        """(m, 9, 9) symmetric triplet sub-matrices, in the sorted camera order of each triplet."""
        return assemble_triplets(self.blocks, self.triplet_pair_index(triplets))


def assemble_triplets(blocks: np.ndarray, tp: np.ndarray) -> np.ndarray:
    """Build (m, 9, 9) triplet matrices from pair blocks and (m, 3) pair indices (ab, ac, bc)."""
    m = len(tp)
    M = np.zeros((m, 9, 9))
    for (r, c), k in (((0, 1), 0), ((0, 2), 1), ((1, 2), 2)):
        b = blocks[tp[:, k]]
        M[:, 3 * r:3 * r + 3, 3 * c:3 * c + 3] = b
        M[:, 3 * c:3 * c + 3, 3 * r:3 * r + 3] = np.swapaxes(b, 1, 2)
    return M


def triplet_upper_blocks(M: np.ndarray) -> np.ndarray:
    """(m, 3, 3, 3): the symmetrised blocks (ab, ac, bc) of triplet matrices M (m, 9, 9)."""
    S = 0.5 * (M + np.swapaxes(M, 1, 2))
    return np.stack([S[:, 0:3, 3:6], S[:, 0:3, 6:9], S[:, 3:6, 6:9]], axis=1)


# ---------------------------------------------------------------------------
# normalisation


def hartley_normalisers(keypoints: list[np.ndarray], sizes: np.ndarray, anisotropic_ratio: float = 2.0) -> np.ndarray:
    """Per image N_i mapping pixels to normalised coordinates: zero mean, mean squared distance 1.

    The scaling is anisotropic when the x and y spreads differ by more than
    `anisotropic_ratio` (a wide KITTI frame, for instance). Images without
    keypoints use their size.
    """
    N = np.zeros((len(keypoints), 3, 3))
    for i, x in enumerate(keypoints):
        if len(x) >= 2:
            mu = x.mean(axis=0)
            sd = np.sqrt(((x - mu) ** 2).mean(axis=0))
        else:
            mu = sizes[i] / 2.0
            sd = sizes[i] / np.sqrt(12.0)
        sd = np.maximum(sd, 1e-9)
        if max(sd) / min(sd) > anisotropic_ratio:
            s = 1.0 / (np.sqrt(2.0) * sd)  # each axis gets variance 1/2
        else:
            s = np.full(2, 1.0 / np.sqrt(np.sum(sd ** 2)))
        N[i] = [[s[0], 0, -s[0] * mu[0]], [0, s[1], -s[1] * mu[1]], [0, 0, 1]]
    return N


def normalise_blocks(F: PairBlocks, N: np.ndarray) -> PairBlocks:
    """Express each block in normalised coordinates: N_i^-T F_ij N_j^-1, unit Frobenius."""
    Ninv = np.linalg.inv(N)
    i, j = F.pairs[:, 0], F.pairs[:, 1]
    return F.copy(unit_frobenius(np.swapaxes(Ninv[i], 1, 2) @ F.blocks @ Ninv[j]))


# ---------------------------------------------------------------------------
# the paper's conditions


@dataclass
class Spectrum:
    """Eigen-structure of a symmetric matrix relative to its largest |eigenvalue|."""

    eigenvalues: np.ndarray  # sorted by decreasing |value|
    rank: int
    n_positive: int
    n_negative: int


def spectrum(M: np.ndarray, rel_tol: float = 1e-8) -> Spectrum:
    w = np.linalg.eigvalsh(0.5 * (M + M.T))
    w = w[np.argsort(-np.abs(w))]
    big = np.abs(w) > rel_tol * max(np.abs(w[0]), 1e-300)
    return Spectrum(w, int(big.sum()), int((w[big] > 0).sum()), int((w[big] < 0).sum()))


def satisfies_general_position(M: np.ndarray, rel_tol: float = 1e-8) -> bool:
    """Rank 6 with 3 positive and 3 negative eigenvalues (GPSFM / GESFM)."""
    s = spectrum(M, rel_tol)
    return (s.rank, s.n_positive, s.n_negative) == (6, 3, 3)


def satisfies_collinear_f(M: np.ndarray, rel_tol: float = 1e-8) -> bool:
    """Theorem 2: rank 4, 2 positive and 2 negative eigenvalues, every block row of rank 2."""
    s = spectrum(M, rel_tol)
    if (s.rank, s.n_positive, s.n_negative) != (4, 2, 2):
        return False
    n = M.shape[0] // 3
    scale = np.abs(s.eigenvalues[0])
    for i in range(n):
        sv = np.linalg.svd(M[3 * i:3 * i + 3], compute_uv=False)
        if not (sv[1] > rel_tol * scale and sv[2] <= rel_tol * scale * 10):
            return False
    return True


def satisfies_collinear_e(M: np.ndarray, rel_tol: float = 1e-8) -> bool:
    """Theorem 1: eigenvalues l, l, -l, -l and sqrt(.5)(X+Y) blocks V_i with V_i^T V_i = I/n.

    The eigenvectors of a repeated eigenvalue are determined only up to a
    rotation, so condition 2 is checked for the best rotation between the
    X and Y bases (a 2x2 orthogonal Procrustes search over a fine grid and
    both reflections).
    """
    s = spectrum(M, rel_tol)
    if (s.rank, s.n_positive, s.n_negative) != (4, 2, 2):
        return False
    lam = np.abs(s.eigenvalues[:4])
    if np.ptp(lam) > 1e-6 * lam.max():
        return False
    return collinear_e_block_residual(M) < 1e-6


def collinear_e_block_residual(M: np.ndarray) -> float:
    """min over the X/Y basis freedom O of sum_i ||V_i^T V_i - I/n||_F, times n.

    V = sqrt(.5)(X + Y O) with O a 2x2 rotation or reflection: a fine grid,
    then a local polish of the best angle.
    """
    from scipy.optimize import minimize_scalar

    n = M.shape[0] // 3
    _, v = np.linalg.eigh(0.5 * (M + M.T))
    X, Y = v[:, -2:], v[:, :2]

    def residual(theta, flip):
        c, s_ = np.cos(theta), np.sin(theta)
        O = np.stack([np.stack([c, s_ if flip else -s_], -1), np.stack([s_, -c if flip else c], -1)], -2)
        V = np.sqrt(0.5) * (X + Y @ O)  # (..., 3n, 2)
        V = V.reshape(V.shape[:-2] + (n, 3, 2))
        G = np.einsum("...iak,...ial->...ikl", V, V)
        return n * np.sqrt(np.sum((G - np.eye(2) / n) ** 2, axis=(-3, -2, -1)))

    grid = np.linspace(0, 2 * np.pi, 3601)
    best = np.inf
    for flip in (False, True):
        r = residual(grid, flip)
        k = int(np.argmin(r))
        res = minimize_scalar(residual, bounds=(grid[k] - 0.01, grid[k] + 0.01), args=(flip,),
                              method="bounded", options={"xatol": 1e-12})
        best = min(best, float(r[k]), float(res.fun))
    return best


def triplet_consistency(M: np.ndarray, rank: int = 6) -> np.ndarray:
    """Per triplet, the share of spectral energy beyond `rank`: 0 for a consistent triplet.

    M is (m, 9, 9); blocks should have comparable scale (unit Frobenius).
    """
    w = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))
    w2 = np.sort(w ** 2, axis=1)[:, ::-1]
    total = w2.sum(axis=1)
    return np.sqrt(np.divide(w2[:, rank:].sum(axis=1), total, out=np.zeros(len(M)), where=total > 0))


def triplet_realisability(M: np.ndarray) -> np.ndarray:
    """Per triplet, how far its three tensors are from being realised by three cameras: 0 when they are.

    Cameras P_a = [[e_a]x F_ab | e_a], P_b = [I | 0] realise F_ab, and every
    P_c = [[e_c]x F_cb | 0] + e_c a^T realises F_cb. F_ca is realised too
    when P_c^T F_ca P_a is skew-symmetric (Hartley and Zisserman, result
    9.12), which is linear in a: the score is the symmetric share of that
    4x4 matrix for the least-squares a, averaged over the three choices of
    the tested block. Unlike the energy beyond rank 6 (`triplet_consistency`)
    it does not go blind when the centres are collinear: a collinear
    triplet is consistent at rank 4, and the two spare dimensions of rank 6
    absorb most of a wrong tensor (20 KITTI-like cameras with 20 % random
    tensors: the rank-6 score of the spoiled triplets started at 0, below
    the sound ones' 0.002; this one starts at 0.08, above their 0.010).
    M (m, 9, 9) holds blocks of comparable scale (unit Frobenius).
    """
    E4 = np.eye(4)
    scores = np.zeros(len(M))
    for order in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        idx = np.concatenate([np.arange(3 * k, 3 * k + 3) for k in order])
        Mp = M[:, idx][:, :, idx]
        Pa, Mc, ec = realising_cameras(Mp[:, 0:3, 3:6], np.swapaxes(Mp[:, 3:6, 6:9], 1, 2))
        C, g = fundamental_product(Pa, Mc, ec, np.swapaxes(Mp[:, 0:3, 6:9], 1, 2))  # P_c^T F_ca P_a = C + a g^T
        A, rhs = skew_equations(C, g)
        AtA = np.swapaxes(A, 1, 2) @ A
        AtA += 1e-12 * np.maximum(np.trace(AtA, axis1=1, axis2=2), 1e-300)[:, None, None] * E4
        a = np.linalg.solve(AtA, np.einsum("mri,mr->mi", A, rhs)[..., None])[..., 0]
        S = C + a[:, :, None] * g[:, None, :]
        sym = 0.5 * (S + np.swapaxes(S, 1, 2))
        scores += np.linalg.norm(sym, axis=(1, 2)) / np.maximum(np.linalg.norm(S, axis=(1, 2)), 1e-300)
    return scores / 3.0


def cameras_to_vt(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Write finite cameras P_i = V_i^-T [I | -t_i]: return V (n, 3, 3) and t (n, 3)."""
    A = P[..., :3]
    V = np.swapaxes(np.linalg.inv(A), -1, -2)
    t = -np.linalg.solve(A, P[..., 3:])[..., 0]
    return V, t


def nview_from_cameras(P: np.ndarray, pairs: np.ndarray | None = None) -> PairBlocks:
    """The consistent n-view matrix of cameras P (n, 3, 4): F_ij = V_i ([t_i]x - [t_j]x) V_j^T.

    With calibrated cameras R [I | -C] this is the n-view essential matrix.
    """
    n = len(P)
    if pairs is None:
        pairs = np.stack(np.triu_indices(n, 1), axis=1)
    V, t = cameras_to_vt(P)
    i, j = pairs[:, 0], pairs[:, 1]
    return PairBlocks(n, pairs, V[i] @ skew(t[i] - t[j]) @ np.swapaxes(V[j], 1, 2))
