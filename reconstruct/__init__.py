"""Reconstruct: COLMAP calibration, dense depth, fusion and proxy (in progress: evaluation first)."""
