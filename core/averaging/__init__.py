"""Averaging bifocal tensors over a triplet cover (GPSFM, GESFM, R4) and virtual cameras."""
