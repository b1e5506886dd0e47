"""Cameras from consistent triplets, stitching into one frame, and triangulation."""
