"""Synthetic scenes with ground truth, for tests and benchmarks.

A scene is cameras (K, R camera-from-world, centre C), 3D points and the
pixel observations of the points that each camera sees. `measure` turns a
scene into the same `ViewGraph` that real images produce: keypoints,
putative matches with a chosen outlier fraction, and pairwise E or F, either
exact or estimated with RANSAC from the noisy matches.

Layouts: `random` and `ring` (general position), `line` (exactly collinear
centres), `near_line` (collinear up to a lateral deviation), `mixed` (a
collinear run joined to a general-position group) and `kitti` (cameras on a
real KITTI trajectory, looking forward, with facade and ground points).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import fundamental_from_cameras, project_to_so3, projection_from_pose, rotation_about, skew
from .viewgraph import ViewGraph

# Bundled copies of shared/data/kitti_poses (source and licence beside them).
KITTI_POSES = Path(__file__).resolve().parents[1] / "resources" / "kitti_poses"
KITTI_K = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])
KITTI_SIZE = (1226, 370)

LAYOUTS = ("random", "ring", "line", "near_line", "mixed", "kitti")


@dataclass(frozen=True)
class SceneOptions:
    """What scene to draw. Distances are in metres; the camera spacing is `spacing`."""

    layout: str = "random"
    n_cameras: int = 10
    n_points: int = 400
    seed: int = 0
    spacing: float = 1.0
    lateral_deviation: float = 0.0  # near_line: std of the sideways offsets
    n_line: int | None = None  # mixed: cameras in the collinear run (default half)
    kitti_sequence: str = "00"
    kitti_start: int = 0
    kitti_step: int = 1
    kitti_poses_dir: Path | None = None
    max_depth: float = 60.0


@dataclass(frozen=True)
class MeasureOptions:
    """How observations become measured matches and tensors."""

    noise_px: float = 0.0
    outlier_fraction: float = 0.0
    calibrated: bool = True
    exact: bool = False  # tensors from the true cameras instead of RANSAC
    ransac_threshold_px: float = 1.0
    min_common: int = 12  # fewest shared points for a pair to be matched
    max_pairs_per_image: int | None = None  # keep only each image's strongest pairs
    seed: int = 0
    threads: int = 1  # processes for the two-view RANSAC; the result does not depend on it


@dataclass
class Scene:
    """Ground truth: cameras, points and which camera sees which point."""

    K: np.ndarray  # (n, 3, 3)
    R: np.ndarray  # (n, 3, 3) camera from world
    C: np.ndarray  # (n, 3) centres
    points: np.ndarray  # (N, 3)
    sizes: np.ndarray  # (n, 2)
    visible: np.ndarray  # (n, N) bool
    options: SceneOptions = field(default_factory=SceneOptions)

    @property
    def n_cameras(self) -> int:
        return len(self.C)

    @property
    def P(self) -> np.ndarray:
        return projection_from_pose(self.K, self.R, self.C)

    def project(self, cameras=None, points=None) -> np.ndarray:
        """Exact pixel projections (cameras, points, 2); all of each by default."""
        P = self.P if cameras is None else self.P[cameras]
        X = self.points if points is None else self.points[points]
        Xh = np.concatenate([X, np.ones((len(X), 1))], axis=1)
        x = np.einsum("cij,nj->cni", P, Xh)
        return x[..., :2] / x[..., 2:]

    def project_visible(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """The points camera c sees and their exact pixel positions."""
        idx = np.flatnonzero(self.visible[c])
        return idx, self.project([c], idx)[0]

    def depths(self) -> np.ndarray:
        """(n, N) depth of every point in every camera."""
        return np.einsum("cj,cnj->cn", self.R[:, 2], self.points[None] - self.C[:, None])


# ---------------------------------------------------------------------------
# layouts


def _look_at(C: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """Camera-from-world rotations looking from C towards target (x right, y down, z forward)."""
    z = target - C
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    up = np.broadcast_to(np.asarray(up, float), z.shape)
    x = np.cross(z, up)
    bad = np.linalg.norm(x, axis=-1) < 1e-6
    x[bad] = np.cross(z[bad], [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-2)


def _jitter(R: np.ndarray, rng, degrees: float) -> np.ndarray:
    if degrees <= 0:
        return R
    axes = rng.normal(size=(len(R), 3))
    angles = np.radians(rng.normal(scale=degrees, size=len(R)))
    return rotation_about(axes, angles) @ R


def _street_points(rng, C: np.ndarray, R: np.ndarray, n: int, depth=(3.0, 30.0)) -> np.ndarray:
    """Facade and ground points around forward-looking cameras, in each camera's own frame."""
    owner = rng.integers(0, len(C), size=n)
    kind = rng.random(n)
    z = rng.uniform(*depth, size=n)
    x = np.where(rng.random(n) < 0.5, -1.0, 1.0) * rng.uniform(4.0, 12.0, size=n)
    y = rng.uniform(-4.0, 1.5, size=n)
    ground = kind < 0.35
    x[ground] = rng.uniform(-8.0, 8.0, size=int(ground.sum()))
    y[ground] = 1.65
    local = np.stack([x, y, z], axis=1)
    return C[owner] + np.einsum("nji,nj->ni", R[owner], local)


def _cameras_on_line(o: SceneOptions, rng, lateral: float) -> tuple[np.ndarray, np.ndarray]:
    n = o.n_cameras
    s = np.arange(n) * o.spacing
    C = np.stack([np.zeros(n), np.zeros(n), s], axis=1)
    if lateral > 0:
        C[:, 0] += rng.normal(scale=lateral, size=n)
        C[:, 1] += rng.normal(scale=lateral * 0.3, size=n)
    R = _jitter(np.repeat(np.eye(3)[None], n, axis=0), rng, 2.0)
    return R, C


def _kitti_cameras(o: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    folder = Path(o.kitti_poses_dir) if o.kitti_poses_dir else KITTI_POSES
    poses = np.loadtxt(folder / f"{o.kitti_sequence}.txt").reshape(-1, 3, 4)
    idx = o.kitti_start + o.kitti_step * np.arange(o.n_cameras)
    if idx[-1] >= len(poses):
        raise ValueError(f"KITTI sequence {o.kitti_sequence} has {len(poses)} poses, need index {idx[-1]}")
    Rwc, C = project_to_so3(poses[idx, :, :3]), poses[idx, :, 3]  # the file rounds to 7 digits
    return np.swapaxes(Rwc, -1, -2), C.copy()


def make_scene(o: SceneOptions) -> Scene:
    """Draw cameras and points for layout `o.layout`."""
    rng = np.random.default_rng(o.seed)
    n = o.n_cameras
    if o.layout not in LAYOUTS:
        raise ValueError(f"unknown layout {o.layout!r}; choose from {', '.join(LAYOUTS)}")
    street = o.layout in ("line", "near_line", "kitti")
    if o.layout == "kitti":
        K1, size = KITTI_K, KITTI_SIZE
    else:
        K1, size = np.array([[800.0, 0, 512.0], [0, 800.0, 384.0], [0, 0, 1]]), (1024, 768)
    if o.layout == "random":
        C = rng.uniform(-1, 1, size=(n, 3)) * np.array([4.0, 1.5, 1.0]) + np.array([0, 0, -8.0])
        R = _look_at(C, rng.normal(scale=0.3, size=(n, 3)))
        pts = rng.uniform(-2.5, 2.5, size=(o.n_points, 3))
    elif o.layout == "ring":
        a = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.normal(scale=0.02, size=n)
        C = np.stack([8 * np.cos(a), rng.normal(scale=0.3, size=n), 8 * np.sin(a)], axis=1)
        R = _look_at(C, np.zeros((n, 3)))
        pts = rng.uniform(-2.0, 2.0, size=(o.n_points, 3))
    elif o.layout in ("line", "near_line"):
        R, C = _cameras_on_line(o, rng, o.lateral_deviation if o.layout == "near_line" else 0.0)
        pts = _street_points(rng, C, R, o.n_points)
    elif o.layout == "kitti":
        R, C = _kitti_cameras(o)
        pts = _street_points(rng, C, R, o.n_points)
    else:  # mixed
        R, C, pts = _mixed(o, rng)
    K = np.repeat(K1[None], n, axis=0)
    sizes = np.repeat(np.array(size, float)[None], n, axis=0)
    scene = Scene(K, R, C, pts, sizes, np.zeros((n, len(pts)), bool), o)
    # the mixed run only sees 22 m ahead, so its start does not see the plaza
    far = min(o.max_depth, 22.0) if o.layout == "mixed" else o.max_depth if street else np.inf
    chunk = max(1, int(2e7 // max(len(pts), 1)))  # bounded memory for thousands of cameras
    for c0 in range(0, n, chunk):
        cams = np.arange(c0, min(n, c0 + chunk))
        x = scene.project(cams)
        d = np.einsum("cj,cnj->cn", R[cams, 2], pts[None] - C[cams, None])
        sz = sizes[cams, None]
        inside = (x[..., 0] >= 0) & (x[..., 0] < sz[..., 0]) & (x[..., 1] >= 0) & (x[..., 1] < sz[..., 1])
        scene.visible[cams] = inside & (d > 0.5) & (d < far)
    return scene


def _mixed(o: SceneOptions, rng):
    """A forward-looking collinear run down a street that ends at a plaza, where the
    other cameras stand in general position around a monument."""
    n_line = o.n_line if o.n_line is not None else o.n_cameras // 2
    n_gen = o.n_cameras - n_line
    s = np.arange(n_line) * o.spacing * 2.0
    C_line = np.stack([np.zeros(n_line), np.zeros(n_line), s], axis=1)
    R_line = _jitter(np.repeat(np.eye(3)[None], n_line, axis=0), rng, 1.0)
    end = s[-1] if n_line else 0.0
    centre = np.array([0.0, -1.0, end + 14.0])
    a = rng.uniform(-0.9, 0.9, size=n_gen) * np.pi / 2 + np.pi
    r = rng.uniform(5.0, 8.0, size=n_gen)
    C_gen = centre + np.stack([r * np.sin(a), rng.uniform(-1.5, 0.5, n_gen), r * np.cos(a)], axis=1)
    R_gen = _look_at(C_gen, centre + rng.normal(scale=0.3, size=(n_gen, 3)))
    n_street = o.n_points // 2
    street = _street_points(rng, C_line, R_line, n_street, depth=(3.0, 14.0)) if n_line else np.zeros((0, 3))
    monument = centre + rng.uniform(-2.5, 2.5, size=(o.n_points - n_street, 3))
    return np.concatenate([R_line, R_gen]), np.concatenate([C_line, C_gen]), np.concatenate([street, monument])


# ---------------------------------------------------------------------------
# measurements


def exact_tensors(scene: Scene, pairs: np.ndarray, calibrated: bool) -> np.ndarray:
    """Unit-Frobenius E (normalised coordinates) or F (pixels) from the true cameras."""
    i, j = pairs[:, 0], pairs[:, 1]
    if calibrated:
        R, C = scene.R, scene.C
        # E_ij = R_i [C_i - C_j]x R_j^T relates K^-1 x_i and K^-1 x_j.
        E = R[i] @ skew(C[i] - C[j]) @ np.swapaxes(R[j], -1, -2)
        T = E
    else:
        P = scene.P
        T = fundamental_from_cameras(P[i], P[j])
    return T / np.linalg.norm(T, axis=(1, 2), keepdims=True)


def measure(scene: Scene, m: MeasureOptions = MeasureOptions()) -> ViewGraph:
    """Keypoints, noisy matches with outliers, and measured pairwise tensors.

    Every random draw happens here, in pair order, before the RANSAC of the
    pairs runs (in `m.threads` processes), so the graph is the same for any
    number of threads.
    """
    from scipy.sparse import csr_matrix

    from .parallel import parallel_map  # the same process pool that real images use

    rng = np.random.default_rng(m.seed + 7919 * scene.options.seed)
    n = scene.n_cameras
    vis = scene.visible
    # keypoints: each visible point, with Gaussian noise; kp_of[c, p] is its index in image c
    kp_of = -np.ones(vis.shape, dtype=np.int32)
    keypoints = []
    for c in range(n):
        idx, x = scene.project_visible(c)
        kp_of[c, idx] = np.arange(len(idx))
        keypoints.append(x + rng.normal(scale=m.noise_px, size=(len(idx), 2)) if m.noise_px > 0 else x)
    V = csr_matrix(vis.astype(np.int32))
    common = (V @ V.T).toarray()
    ii, jj = np.nonzero(np.triu(common >= m.min_common, 1))
    if m.max_pairs_per_image is not None:
        ii, jj = _strongest_pairs(ii, jj, common, m.max_pairs_per_image)
    pairs = np.stack([ii, jj], axis=1).astype(int)
    K = scene.K if m.calibrated else None
    matches, truly, seeds = [], [], []
    for i, j in pairs:
        pts = np.flatnonzero(vis[i] & vis[j])
        match = np.stack([kp_of[i, pts], kp_of[j, pts]], axis=1)
        good = np.ones(len(match), bool)
        n_out = int(round(m.outlier_fraction * len(match)))
        if n_out:
            rows = rng.choice(len(match), size=n_out, replace=False)
            match[rows, 1] = rng.integers(0, len(keypoints[j]), size=n_out)
            good[rows] = False
        matches.append(match)
        truly.append(good)
        seeds.append(0 if m.exact else int(rng.integers(1 << 31)))
    if m.exact:
        T = exact_tensors(scene, pairs, m.calibrated)
        E = T if m.calibrated else [None] * len(pairs)
        F = [_f_from_e(t, scene.K[i], scene.K[j]) for t, (i, j) in zip(T, pairs)] if m.calibrated else T
        results = list(zip(F, E, truly))
    else:
        jobs = [(keypoints[i][mt[:, 0]], keypoints[j][mt[:, 1]], None if K is None else K[i],
                 None if K is None else K[j], m.ransac_threshold_px, s)
                for (i, j), mt, s in zip(pairs, matches, seeds)]
        results = parallel_map(_ransac_pair, jobs, threads=m.threads)
    n_tried = len(results)
    kept = [p for p, res in enumerate(results) if res is not None and res[2].sum() >= 8]
    inliers = [matches[p][results[p][2]] for p in kept]
    putative = [matches[p] for p in kept]
    Fs = [results[p][0] for p in kept]
    Es = [results[p][1] for p in kept]
    pairs = pairs[kept].reshape(-1, 2)
    return ViewGraph(
        names=[f"cam{c:04d}.png" for c in range(n)],
        sizes=scene.sizes.copy(),
        keypoints=keypoints,
        pairs=pairs,
        inliers=inliers,
        F=np.array(Fs).reshape(-1, 3, 3),
        K=None if K is None else K.copy(),
        E=np.array(Es).reshape(-1, 3, 3) if m.calibrated else None,
        putative=putative,
        info={"source": "synthetic", "layout": scene.options.layout, "n_pairs_tried": n_tried},
    )


def _ransac_pair(xi, xj, Ki, Kj, threshold_px, seed):
    """The two-view step that real images use, as a picklable job for the pool."""
    from .frontend.twoview import estimate_pair

    return estimate_pair(xi, xj, Ki, Kj, threshold_px=threshold_px, seed=seed)


def _f_from_e(E: np.ndarray, Ki: np.ndarray, Kj: np.ndarray) -> np.ndarray:
    F = np.linalg.inv(Ki).T @ E @ np.linalg.inv(Kj)
    return F / np.linalg.norm(F)


def _strongest_pairs(ii, jj, common, k):
    """Keep a pair if it is among the k strongest of either of its images."""
    w = common[ii, jj]
    keep = np.zeros(len(ii), bool)
    for side in (ii, jj):
        order = np.lexsort((-w, side))
        rank = np.empty(len(order), int)
        s = side[order]
        start = np.searchsorted(s, s, side="left")
        rank[order] = np.arange(len(order)) - start
        keep |= rank < k
    return ii[keep], jj[keep]

