"""The viewing graph, point tracks and the triplet cover."""
