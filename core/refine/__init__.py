"""Bundle adjustment: Euclidean (pycolmap / Ceres) and projective."""
