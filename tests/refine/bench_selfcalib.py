"""Focal length after the metric upgrade on synthetic street sequences (KITTI trajectories).

    cd /work/main && OPENBLAS_NUM_THREADS=1 python tests/refine/bench_selfcalib.py [--sequence 00] [--step 1]
        [--noise 0.5] [--points 1500] [--seeds 5] [--layout kitti] [--pp-sigma 0.02]

For each seed: the scene (10 cameras on the KITTI trajectory, focal 707.09 px,
principal point 11 px left of the image centre), noisy tracks, a projective
start (random projective frame, 1e-4 camera noise), the projective bundle
adjustment, then `metric_upgrade` with the tracks. Prints the focal error of
the algebraic upgrade (constraints only) and of the final result (with the
Euclidean focal search when the motion is near-critical), and the time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from refine_scenes import projective_start, tracks_from_scene  # noqa: E402

from core.refine.projective import projective_bundle_adjust  # noqa: E402
from core.refine.selfcalib import SelfCalibOptions, metric_upgrade  # noqa: E402
from core.synthetic import SceneOptions, make_scene  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--layout", default="kitti")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--step", type=int, default=1)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--pp-sigma", default="0.02", help="principal point prior std / max(w, h); 0 = fixed, none = free")
    a = ap.parse_args()
    sig = None if a.pp_sigma.lower() == "none" else float(a.pp_sigma)
    errs, errs_alg = [], []
    for seed in range(a.seeds):
        rng = np.random.default_rng(seed)
        scene = make_scene(SceneOptions(layout=a.layout, n_cameras=10, n_points=a.points, seed=seed,
                                        kitti_sequence=a.sequence, kitti_step=a.step))
        tracks, kept = tracks_from_scene(scene, a.noise, rng)
        P0, X0, _ = projective_start(scene, tracks, rng, 1e-4)
        ba = projective_bundle_adjust(P0, X0, tracks)
        t = time.perf_counter()
        up = metric_upgrade(ba.P, scene.sizes, ba.X_h, tracks, SelfCalibOptions(principal_point_sigma=sig))
        secs = time.perf_counter() - t
        f = scene.K[0, 0, 0]
        e = 100 * (up.focal[0] / f - 1)
        ea = 100 * (up.info["focal_algebraic_px"] / f - 1)
        errs.append(e)
        errs_alg.append(ea)
        pp = up.info.get("principal_point_offset_px")
        print(f"seed {seed}: {tracks.n_tracks} tracks, {len(tracks.track)} obs, projective BA {ba.mean_error_after:.3f} px, "
              f"max rotation {up.info['max_rotation_deg']:.2f} deg, focal error algebraic {ea:+.1f}%, "
              f"final {e:+.2f}% (search {up.info['refined']}, estimated std {100 * up.info.get('focal_std_rel', np.nan):.1f}%, "
              f"pp offset {np.round(pp, 1) if pp else None} px), {secs:.1f} s")
    errs = np.abs(errs)
    print(f"|focal error| final: median {np.median(errs):.2f}%, max {np.max(errs):.2f}%, within 5%: "
          f"{np.mean(errs < 5) * 100:.0f}%; algebraic median {np.median(np.abs(errs_alg)):.1f}%")


if __name__ == "__main__":
    main()
