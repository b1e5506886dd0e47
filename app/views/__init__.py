"""The three linked views: viewing graph, triplet cover, 3D scene."""
