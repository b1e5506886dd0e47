"""Metrics against ground truth, exactly as ../shared/EVALUATION.md defines them.

Rotations here are camera-from-world (x_cam = R (X - C)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import project_to_so3, rotation_angle_deg


@dataclass
class PoseErrors:
    position: np.ndarray  # (k,) per registered camera, ground-truth units
    rotation_deg: np.ndarray  # (k,)
    scale: float
    registered_fraction: float

    @property
    def mean_position(self) -> float:
        return float(np.mean(self.position)) if len(self.position) else float("nan")

    @property
    def median_position(self) -> float:
        return float(np.median(self.position)) if len(self.position) else float("nan")

    @property
    def mean_rotation(self) -> float:
        return float(np.mean(self.rotation_deg)) if len(self.rotation_deg) else float("nan")

    def as_dict(self) -> dict:
        return {"mean_position_error": self.mean_position, "median_position_error": self.median_position,
                "mean_rotation_error_deg": self.mean_rotation, "registered_fraction": self.registered_fraction}


def align_similarity(R_est, C_est, R_gt, C_gt):
    """(s, A, tau) with C_gt ~ s A C_est + tau.

    The rotation comes from the orientations (the chordal mean of
    R_gt,i^T R_est,i), not from the centres: for collinear centres a fit on
    positions alone leaves the roll about the line free.
    """
    A = project_to_so3(np.einsum("kji,kjl->il", R_gt, R_est))
    ce = C_est @ A.T
    me, mg = ce.mean(axis=0), C_gt.mean(axis=0)
    de, dg = ce - me, C_gt - mg
    # a negative scale would turn the centres inside out: no similarity does that, so it is not allowed
    s = max(float(np.sum(de * dg) / max(np.sum(de * de), 1e-300)), 0.0)
    return s, A, mg - s * me


def pose_errors(R_est, C_est, registered, R_gt, C_gt) -> PoseErrors:
    """Position and rotation errors of the registered cameras after similarity alignment."""
    reg = np.asarray(registered, bool)
    k = np.flatnonzero(reg)
    if len(k) < 2:
        return PoseErrors(np.zeros(0), np.zeros(0), float("nan"), len(k) / len(reg))
    s, A, tau = align_similarity(R_est[k], C_est[k], R_gt[k], C_gt[k])
    pos = np.linalg.norm(s * C_est[k] @ A.T + tau - C_gt[k], axis=1)
    rot = rotation_angle_deg(R_gt[k] @ A @ np.swapaxes(R_est[k], 1, 2))
    return PoseErrors(pos, rot, s, len(k) / len(reg))


def mean_of_means(values) -> dict:
    """Over several sub-sequences: the mean of the per-sub-sequence means and their median."""
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if len(v) == 0:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(len(v))}
