"""The `linea benchmark` subcommands."""

from __future__ import annotations


def add_arguments(p):
    bsub = p.add_subparsers(dest="suite", required=True)
    from . import ablation, auto, averaging, defaults, kitti, photos, scale, synthetic, tracks

    for suite in (averaging, synthetic, kitti, tracks, scale, ablation, auto, photos, defaults):
        suite.add_parser(bsub)
    return p
