"""The reconstruction that every pipeline returns, and every exporter and view reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .tracks import Tracks


@dataclass
class Model:
    """Cameras and points of one connected reconstruction.

    `P[i]` is the 3x4 pixel projection matrix of image i (NaN where not
    registered). In the calibrated (or metric-upgraded) case `K`, `R`
    (camera from world) and `C` (centre) are filled too, with P = K R [I | -C].
    `tracks` observations index `points` by track id.
    """

    names: list[str]
    sizes: np.ndarray  # (n, 2)
    registered: np.ndarray  # (n,) bool
    P: np.ndarray  # (n, 3, 4)
    points: np.ndarray  # (N, 3)
    tracks: Tracks
    K: np.ndarray | None = None  # (n, 3, 3)
    R: np.ndarray | None = None  # (n, 3, 3)
    C: np.ndarray | None = None  # (n, 3)
    colors: np.ndarray | None = None  # (N, 3) uint8
    metric: bool = False  # Euclidean up to scale (calibrated, or self-calibrated)
    info: dict = field(default_factory=dict)

    @property
    def n_images(self) -> int:
        return len(self.names)

    @property
    def n_registered(self) -> int:
        return int(np.count_nonzero(self.registered))

    def reprojection_errors(self) -> np.ndarray:
        """Pixel distance of every observation (of a registered image) from its reprojection."""
        from .recovery.triangulate import reprojection_distances

        t = self.tracks
        m = self.registered[t.image]
        Xh = np.concatenate([self.points, np.ones((len(self.points), 1))], axis=1)
        return reprojection_distances(self.P, Xh, t.image[m], t.track[m], t.xy[m])

    def mean_reprojection_error(self) -> float:
        e = self.reprojection_errors()
        return float(np.mean(e)) if len(e) else float("nan")
